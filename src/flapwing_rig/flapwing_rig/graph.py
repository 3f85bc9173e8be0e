"""Run a graph of ROS 2 executables as separate processes (``launch`` is not installable here).

A :class:`GraphRunner` starts each :class:`ProcessSpec` the way ``ros2 run PKG EXE`` does (the
executable ``<prefix>/lib/<pkg>/<exe>`` found through the ament index), prefixes every output line
with the process name, watches the processes, and stops the whole graph when one dies: the
processes marked ``stop_first`` (the rig node, which owns the motor) get SIGINT first and are
waited for, then the rest in reverse start order. It imports no ROS Python module, so it also
supervises a graph on a bench PC with ROS 2 from apt.

Graph files are YAML::

    namespace: /flapwing          # passed to every node as  --ros-args -r __ns:=...
    processes:
      - name: rig
        package: flapwing_rig
        executable: rig
        params_file: config/rig.yaml      # optional, relative to the graph file
        parameters: {autostart: true}     # optional, become -p name:=value
        args: []                          # optional, before --ros-args
        ready: 'activated'                # optional regex awaited in the output before the next
        stop_first: true                  # optional: stopped before everything else
        required: true                    # default: the graph stops if it exits
        ends_graph: false                 # a programme whose clean exit ends the run
        nice: 0                           # optional niceness change (-20..19; < 0 needs
                                          # CAP_SYS_NICE: without it the process runs at 0)
        respawn: false                    # restart it when it exits (as ROS 2 launch's respawn)
        respawn_delay: 1.0                # [s] before the first restart; doubled per restart
        respawn_max_retries: 5            # restarts allowed; one more exit stops the graph

``bench`` and ``ros2 launch`` also read ROS 2 launch files (``*.launch.yaml``) through
:mod:`flapwing_rig.launch_file`.

Respawn: a process with ``respawn: true`` that exits while the graph runs is started again after
``respawn_delay`` x 2^k seconds (k = restarts so far, capped at ``RESPAWN_MAX_DELAY_S``), each
restart logged on the runner's output. Past ``respawn_max_retries`` restarts (-1 as in ROS 2
launch means the default bound, ``RESPAWN_DEFAULT_LIMIT``: a respawn storm always ends) the graph
stops with the reason. The motor owner (``stop_first``, the rig node) is never restarted before
``RIG_RESPAWN_MIN_DELAY_S`` has passed: the device's watchdog has stopped the motor by then, and
the rig node starts disarmed, so it never comes back with the motor running.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import yaml


class GraphError(RuntimeError):
    """Raised when a graph cannot be started (bad file, missing executable, not ready in time)."""


@dataclass(frozen=True)
class ProcessSpec:
    """One process of the graph (see the module docstring for the YAML keys)."""

    name: str
    package: str
    executable: str
    args: tuple[str, ...] = ()
    parameters: Mapping[str, Any] = field(default_factory=dict)
    params_file: str | None = None
    ready: str | None = None
    ready_timeout_s: float = 30.0
    stop_first: bool = False
    required: bool = True
    ends_graph: bool = False
    is_node: bool = True
    nice: int = 0
    params_files: tuple[str, ...] = ()
    namespace: str | None = None
    extra_ros_args: tuple[str, ...] = ()
    prefix: tuple[str, ...] = ()
    env: Mapping[str, str] = field(default_factory=dict)
    command: tuple[str, ...] | None = None
    respawn: bool = False
    respawn_delay: float = 1.0
    respawn_max_retries: int = -1


# A respawn storm is bounded: at most this many restarts per process when the entry sets no
# limit, each after respawn_delay x 2^k (capped).
RESPAWN_DEFAULT_LIMIT = 5
RESPAWN_MAX_DELAY_S = 30.0
# Longer than the device-side watchdog (0.2 s firmware contract, 0.5 s in the demo): a rig node
# that died has let the motor stop before a new one opens the port.
RIG_RESPAWN_MIN_DELAY_S = 1.0


def resolve_executable(package: str, executable: str) -> Path:
    """``<prefix>/lib/<package>/<executable>`` through the ament index, exactly as ``ros2 run``.

    Raises:
        GraphError: the package is unknown or has no such executable.
    """
    from ament_index_python.packages import (
        PackageNotFoundError,
        get_package_prefix,
    )

    try:
        prefix = Path(get_package_prefix(package))
    except PackageNotFoundError:
        msg = (
            f'package {package!r} not found on AMENT_PREFIX_PATH (did you source scripts/env.sh?)'
        )
        raise GraphError(msg) from None
    path = prefix / 'lib' / package / executable
    if not (path.is_file() and os.access(path, os.X_OK)):
        msg = f'package {package!r} has no executable {executable!r} (looked at {path})'
        raise GraphError(msg)
    return path


def _ros_value(value: Any) -> str:
    if isinstance(value, str) and not value:
        return "''"  # `-p name:=` alone is not a value for rcl
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, list | tuple):
        return '[' + ','.join(_ros_value(v) for v in value) + ']'
    return str(value)


def command_line(spec: ProcessSpec, namespace: str | None, base_dir: Path | None) -> list[str]:
    """The argv of one process: executable, args, then ``--ros-args`` for nodes."""
    exe = (
        list(spec.command)
        if spec.command
        else [str(resolve_executable(spec.package, spec.executable))]
    )
    cmd = [*spec.prefix, *exe, *spec.args]
    if spec.is_node:
        ros = ['-r', f'__node:={spec.name}']
        ns = spec.namespace or namespace
        if ns:
            ros += ['-r', f'__ns:={ns}']
        for file in (spec.params_file, *spec.params_files):
            if not file:
                continue
            pf = Path(file)
            if base_dir is not None and not pf.is_absolute():
                pf = base_dir / pf
            ros += ['--params-file', str(pf)]
        for key, value in spec.parameters.items():
            ros += ['-p', f'{key}:={_ros_value(value)}']
        cmd += ['--ros-args', *ros, *spec.extra_ros_args]
    return cmd


def load_graph(
    path: Path, arguments: Mapping[str, str] | None = None
) -> tuple[str | None, list[ProcessSpec]]:
    """Read a graph YAML file, or a ROS 2 launch file (``launch:`` root), into process specs.

    Args:
        path: the file.
        arguments: launch arguments (``name -> value``); only for launch files.

    Raises:
        GraphError: the file is malformed (names the offending entry); a launch file with a
            tag the runner does not implement (:class:`flapwing_rig.launch_file.LaunchError`).
    """
    from .launch_file import is_launch_file, read_launch

    if is_launch_file(path):
        return None, read_launch(path, arguments).specs
    if arguments:
        msg = f'{path}: launch arguments ({", ".join(arguments)}) need a launch file'
        raise GraphError(msg)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        msg = f'cannot read graph file {path}: {err}'
        raise GraphError(msg) from None
    if not isinstance(data, dict) or not isinstance(data.get('processes'), list):
        msg = f'{path}: expected a mapping with a "processes" list'
        raise GraphError(msg)
    known = set(ProcessSpec.__dataclass_fields__)
    specs = []
    for i, entry in enumerate(data['processes']):
        unknown = set(entry) - known
        if unknown or not {'name', 'package', 'executable'} <= set(entry):
            msg = f'{path}: process #{i} needs name/package/executable; unknown keys {unknown}'
            raise GraphError(msg)
        entry = dict(entry)
        entry['args'] = tuple(str(a) for a in entry.get('args', ()))
        for key in ('params_files', 'extra_ros_args', 'prefix', 'command'):
            if entry.get(key) is not None:
                entry[key] = tuple(str(a) for a in entry[key])
        specs.append(ProcessSpec(**entry))
    return data.get('namespace'), specs


@dataclass
class _Running:
    spec: ProcessSpec
    proc: subprocess.Popen[str]
    lines: list[str] = field(default_factory=list)
    ready: threading.Event = field(default_factory=threading.Event)
    restarts: int = 0
    exited_at: float | None = None  # monotonic time its exit was seen (respawn pending)


def respawn_delay_s(spec: ProcessSpec, restarts: int) -> float:
    """Wait before restart number ``restarts + 1``: respawn_delay x 2^restarts, bounded."""
    delay = min(RESPAWN_MAX_DELAY_S, max(0.0, spec.respawn_delay) * 2.0**restarts)
    return max(delay, RIG_RESPAWN_MIN_DELAY_S) if spec.stop_first else delay


def respawn_limit(spec: ProcessSpec) -> int:
    """Restarts allowed (a negative ``respawn_max_retries`` means the default bound)."""
    return RESPAWN_DEFAULT_LIMIT if spec.respawn_max_retries < 0 else spec.respawn_max_retries


class GraphRunner:
    """Start, watch and stop a graph of processes.

    Args:
        specs: processes in start order.
        namespace: ROS namespace for every node (``None``: the nodes' defaults).
        base_dir: directory that relative ``params_file`` paths are resolved against.
        env: extra environment for the children (on top of this process's environment).
        log: where prefixed output lines go (default stdout); ``None`` keeps them only in memory.
        on_line: optional callback ``(process_name, line)`` for every output line.
        cwd: working directory of the processes (default: this process's).
    """

    def __init__(
        self,
        specs: Sequence[ProcessSpec],
        *,
        namespace: str | None = None,
        base_dir: Path | None = None,
        env: Mapping[str, str] | None = None,
        log: TextIO | None = sys.stdout,
        on_line: Callable[[str, str], None] | None = None,
        cwd: Path | None = None,
    ) -> None:
        self._specs = list(specs)
        self._cwd = cwd
        self._namespace = namespace
        self._base_dir = base_dir
        self._env = {
            **os.environ,
            # LOCALHOST unless the user widened discovery deliberately before starting us.
            'ROS_AUTOMATIC_DISCOVERY_RANGE': os.environ.get(
                'ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST'
            ),
            'PYTHONUNBUFFERED': '1',
            **(env or {}),
        }
        self._log = log
        self._on_line = on_line
        self._running: list[_Running] = []
        self._lock = threading.Lock()
        self._stopping = False
        self.failure: str | None = None
        self.respawns: list[tuple[float, str, int | None]] = []  # (wall time, name, exit status)

    # -- start -------------------------------------------------------------------------------
    def start(self) -> None:
        """Start every process in order, waiting for each ``ready`` pattern.

        Raises:
            GraphError: an executable is missing, a process exits early or is not ready in time
                (the processes already started are stopped first).
        """
        try:
            for spec in self._specs:
                self._start_one(spec)
        except GraphError:
            self.stop()
            raise

    def _say(self, text: str) -> None:
        if self._log is not None:
            self._log.write(f'[graph] {text}\n')
            self._log.flush()
        if self._on_line is not None:
            self._on_line('graph', text)

    def _start_one(
        self, spec: ProcessSpec, *, wait: bool = True, previous: _Running | None = None
    ) -> None:
        cmd = command_line(spec, self._namespace, self._base_dir)
        if spec.nice:
            # coreutils nice: the niceness is set before exec, so every thread inherits it; a
            # refused negative value is reported by nice on stderr and the command still runs.
            cmd = ['nice', '-n', str(max(-20, min(19, int(spec.nice)))), *cmd]
        proc = subprocess.Popen(
            cmd,
            env={**self._env, **spec.env},
            cwd=self._cwd,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # Ctrl-C in the terminal reaches the runner only
        )

        run = _Running(spec, proc)
        if previous is not None:
            run.lines = previous.lines
            run.restarts = previous.restarts + 1
        pattern = re.compile(spec.ready) if spec.ready else None
        if pattern is None:
            run.ready.set()
        threading.Thread(target=self._pump, args=(run, pattern), daemon=True).start()
        with self._lock:
            if previous is not None and self._stopping:
                # stop() began while this restart was on its way: it must not outlive the graph
                proc.kill()
                proc.wait()
                return
            if previous is not None:
                self._running[self._running.index(previous)] = run
            else:
                self._running.append(run)
        if not wait:
            return
        deadline = time.monotonic() + spec.ready_timeout_s
        while not run.ready.wait(0.05):
            if proc.poll() is not None or time.monotonic() > deadline:
                tail = '\n'.join(run.lines[-15:])
                why = (
                    f'exited with status {proc.returncode}'
                    if proc.poll() is not None
                    else (f'was not ready within {spec.ready_timeout_s} s')
                )
                msg = f'{spec.name} {why}:\n{tail}'
                raise GraphError(msg)

    def _pump(self, run: _Running, pattern: re.Pattern[str] | None) -> None:
        assert run.proc.stdout is not None
        width = max(len(s.name) for s in self._specs)
        for raw in run.proc.stdout:
            line = raw.rstrip('\n')
            run.lines.append(line)
            if len(run.lines) > 2000:
                del run.lines[:1000]
            if pattern is not None and not run.ready.is_set() and pattern.search(line):
                run.ready.set()
            if self._log is not None:
                self._log.write(f'{"[" + run.spec.name + "]":<{width + 2}} {line}\n')
                self._log.flush()
            if self._on_line is not None:
                self._on_line(run.spec.name, line)

    # -- watch -------------------------------------------------------------------------------
    def poll(self) -> str | None:
        """Check the processes once.

        Returns:
            ``None`` while the graph should keep running; ``'done'`` when a process marked
            ``ends_graph`` exited with status 0; otherwise a failure description (a required
            process died), which is also stored in :attr:`failure`.
        """
        with self._lock:
            running = list(self._running)
        for run in running:
            rc = run.proc.poll()
            if rc is None:
                continue
            if run.spec.ends_graph and rc == 0:
                return 'done'
            if run.spec.respawn and not self._stopping:
                state = self._respawn(run, rc)
                if state is None:
                    continue
                self.failure = state
                return state
            if run.spec.required or run.spec.ends_graph:
                tail = '\n'.join(run.lines[-10:])
                self.failure = f'{run.spec.name} exited with status {rc}:\n{tail}'
                return self.failure
        return None

    def _respawn(self, run: _Running, rc: int) -> str | None:
        """Restart ``run`` when its back-off has passed; a failure text past the limit."""
        now = time.monotonic()
        spec = run.spec
        if run.exited_at is None:
            run.exited_at = now
            if run.restarts >= respawn_limit(spec):
                tail = '\n'.join(run.lines[-10:])
                return (
                    f'{spec.name} exited with status {rc} after {run.restarts} restarts '
                    f'(respawn limit {respawn_limit(spec)} reached; graph stopped):\n{tail}'
                )
            self._say(
                f'{spec.name} exited with status {rc}; restart {run.restarts + 1} of '
                f'{respawn_limit(spec)} in {respawn_delay_s(spec, run.restarts):.1f} s'
            )
            return None
        if now - run.exited_at < respawn_delay_s(spec, run.restarts):
            return None
        self.respawns.append((time.time(), spec.name, rc))
        try:
            self._start_one(spec, wait=False, previous=run)
        except (GraphError, OSError) as err:
            return f'{spec.name} could not be restarted: {err}'
        self._say(
            f'{spec.name} restarted (restart {run.restarts + 1}, pid {self.pids()[spec.name]})'
        )
        return None

    def restarts(self) -> dict[str, int]:
        """Restarts so far of every process by name."""
        with self._lock:
            return {r.spec.name: r.restarts for r in self._running}

    def wait(self, timeout_s: float | None = None, period_s: float = 0.1) -> str:
        """Block until the graph is done, fails, or ``timeout_s`` passes ('timeout')."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            state = self.poll()
            if state is not None:
                return state
            if deadline is not None and time.monotonic() > deadline:
                return 'timeout'
            time.sleep(period_s)

    def output(self, name: str) -> list[str]:
        """The captured output lines of one process (the most recent ~1000-2000)."""
        for run in self._running:
            if run.spec.name == name:
                return list(run.lines)
        msg = f'no process named {name!r}'
        raise KeyError(msg)

    def pids(self) -> dict[str, int]:
        """Process id of every started process by name."""
        with self._lock:
            return {r.spec.name: r.proc.pid for r in self._running}

    def returncodes(self) -> dict[str, int | None]:
        """Exit status of every started process (``None`` while running)."""
        return {run.spec.name: run.proc.poll() for run in self._running}

    # -- stop --------------------------------------------------------------------------------
    def stop(self, timeout_s: float = 10.0) -> dict[str, int | None]:
        """Stop the graph: ``stop_first`` processes, then the rest in reverse start order.

        Each gets SIGINT (what Ctrl-C sends to a ``ros2 run`` node), then SIGTERM and SIGKILL if
        it does not exit within ``timeout_s``. Returns the exit status of every process.
        """
        with self._lock:
            self._stopping = True
            running = list(self._running)
        first = [r for r in running if r.spec.stop_first]
        rest = [r for r in reversed(running) if not r.spec.stop_first]
        for group in (first, rest):
            for run in group:
                if run.proc.poll() is None:
                    run.proc.send_signal(signal.SIGINT)
            for run in group:
                self._reap(run, timeout_s)
        return self.returncodes()

    @staticmethod
    def _reap(run: _Running, timeout_s: float) -> None:
        for sig in (None, signal.SIGTERM, signal.SIGKILL):
            if sig is not None and run.proc.poll() is None:
                run.proc.send_signal(sig)
            try:
                run.proc.wait(timeout=timeout_s if sig is None else 3.0)
                return
            except subprocess.TimeoutExpired:
                continue

    def __enter__(self) -> GraphRunner:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
