"""Helpers for the ros and e2e tiers: start installed executables as ``ros2 run`` does, spin."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


def resolve_executable(package: str, executable: str) -> Path:
    """Find ``<prefix>/lib/<package>/<executable>`` through the ament index, like ``ros2 run``.

    Raises:
        FileNotFoundError: the package is not on the ament index or has no such executable.
    """
    from ament_index_python.packages import get_package_prefix

    prefix = Path(get_package_prefix(package))
    path = prefix / 'lib' / package / executable
    if not (path.is_file() and os.access(path, os.X_OK)):
        msg = f'{package} has no executable {executable!r} at {path}'
        raise FileNotFoundError(msg)
    return path


def ros2_run(
    package: str,
    executable: str,
    *args: str,
    env: Mapping[str, str] | None = None,
    ros_args: Sequence[str] = (),
    **popen: Any,
) -> subprocess.Popen[str]:
    """Start an installed executable the way ``ros2 run PKG EXE ARGS --ros-args ...`` does.

    The child inherits the test session's environment (LOCALHOST discovery and the reserved
    ``ROS_DOMAIN_ID``), with ``env`` entries added on top. Output is captured as text.
    """
    if os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        msg = 'refusing to start a ROS process without ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST'
        raise RuntimeError(msg)
    cmd = [str(resolve_executable(package, executable)), *args]
    if ros_args:
        cmd += ['--ros-args', *ros_args]
    child_env = {**os.environ, 'PYTHONUNBUFFERED': '1', **(env or {})}
    popen.setdefault('stdout', subprocess.PIPE)
    popen.setdefault('stderr', subprocess.STDOUT)
    return subprocess.Popen(cmd, env=child_env, text=True, **popen)


def stop(proc: subprocess.Popen[str], sig: int = signal.SIGINT, timeout: float = 10.0) -> str:
    """Send ``sig``, wait for exit (kill after ``timeout``) and return the captured output."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out or ''


def spin_until(executor: Any, predicate: Callable[[], bool], timeout: float = 5.0) -> bool:
    """Spin ``executor`` until ``predicate()`` is true or ``timeout`` seconds pass.

    Always ``spin_once(timeout_sec=0.02)``: rclpy restarts its ready-callback generator whenever
    spin_once's arguments change, and a restarted generator serves the first ready entity again,
    so alternating timeouts can starve a node's later subscriptions. Spin through this helper.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=0.02)
    return predicate()
