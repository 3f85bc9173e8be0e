"""NOT YET COLLECTED (no ``test_`` prefix): the seeded chaos run of the bench graph.

Issue 32 item 4. Written and run on 2026-12-25 but never seen passing: since f35b41e (protocol
v2) the rig node on the pty path (virtual_rig tool + rig node, serial backend) trips ``no_ack``
about 1 s after every motor start, so the motor never runs in the demo graph (test_demo fails
the same way) and the checks below cannot be made. Rename to ``test_chaos.py`` once the motor
runs on that path again and it passes.

The chaos run is the demo's graph from ``launch/bench.launch.yaml`` (virtual rig behind a pty,
rig, simulator, estimator, recorder, live, the freq_sweep programme) with ``respawn:=true
rig_respawn:=true``. Each node in turn gets SIGKILL at a seeded random time within a sweep
step; the test checks what issue 32 item 4 asks: the motor stops within the device watchdog
when the rig or its controller dies, the killed recorder's bag is readable with at most
``flush_interval_s`` lost, the simulator and estimator publish again after their respawn, and
the programme reports the steps that were disturbed.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

from flapwing_rig.graph import (
    RIG_RESPAWN_MIN_DELAY_S,
    GraphRunner,
)
from flapwing_rig.launch_file import read_launch

REPO = Path(__file__).resolve().parents[2]
LAUNCH = REPO / 'src' / 'flapwing_rig' / 'launch' / 'bench.launch.yaml'
SEED = 20261225
WATCHDOG_S = 0.5  # device and node watchdogs of the chaos graph (the demo's values)
STATS_S = 0.1  # virtual_rig --stats-every
FLUSH_INTERVAL_S = 1.0  # recorder.yaml flush_interval_s


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return int(s.getsockname()[1])


class _Lines:
    """Every output line of the graph with its arrival time."""

    def __init__(self) -> None:
        self.lines: list[tuple[float, str, str]] = []
        self.lock = threading.Lock()

    def __call__(self, name: str, line: str) -> None:
        with self.lock:
            self.lines.append((time.monotonic(), name, line))

    def of(self, name: str) -> list[tuple[float, str]]:
        with self.lock:
            return [(t, ln) for t, n, ln in self.lines if n == name]

    def wait(self, name: str, pattern: str, after: float, timeout: float) -> float | None:
        end = time.monotonic() + timeout
        rx = re.compile(pattern)
        while time.monotonic() < end:
            for t, ln in self.of(name):
                if t > after and rx.search(ln):
                    return t
            time.sleep(0.05)
        return None


def _stats(lines: _Lines) -> list[tuple[float, dict[str, object]]]:
    out = []
    for t, ln in lines.of('virtual_rig'):
        if ln.startswith('{') and '"voltage_v"' in ln:
            out.append((t, json.loads(ln)))
    return out


def _wait_running(lines: _Lines, timeout: float) -> bool:
    """Wait until the latest stats line shows the motor driven.

    A trip may have stopped it: the programme re-arms it once per step.
    """
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        stats = _stats(lines)
        if stats and float(stats[-1][1]['voltage_v']) > 0.5:  # type: ignore[arg-type]
            return True
        time.sleep(0.05)
    return False


def _motor_stop_after(lines: _Lines, kill_t: float) -> float:
    """Device seconds from the kill to the first stats line with the motor stopped."""
    stats = _stats(lines)
    before = [s for t, s in stats if t <= kill_t]
    assert before, 'no virtual_rig stats before the kill'
    last = before[-1]
    assert float(last['voltage_v']) > 0.5, f'the motor was not running at the kill: {last}'  # type: ignore[arg-type]
    end = time.monotonic() + 10.0
    while time.monotonic() < end:
        for t, s in _stats(lines):
            if t > kill_t and abs(float(s['voltage_v'])) < 1e-6:  # type: ignore[arg-type]
                return float(s['time_s']) - float(last['time_s'])  # type: ignore[arg-type]
        time.sleep(0.05)
    pytest.fail('the motor did not stop within 10 s of the kill')


def test_chaos_kills_every_node_in_turn(tmp_path: Path) -> None:
    rng = random.Random(SEED)
    bench = REPO / 'src' / 'flapwing_rig' / 'config' / 'virtual_bench.yaml'
    values = {
        'namespace': '/fwchaos',
        'tty': str(tmp_path / 'rig.tty'),
        'rig_source': f'--bench {bench} --stats-every {STATS_S}',
        'bag': '',  # a respawned recorder starts a new rosbag2_<time> folder in the cwd
        'watchdog_s': str(WATCHDOG_S),
        'respawn': 'true',
        'rig_respawn': 'true',
        'programme': 'true',
        'frequencies': '4,5,6,5,4',
        'dwell_cycles': '20',
        'sweep_json': str(tmp_path / 'sweep.json'),
        'live_port': str(_free_port()),
        'live_http_port': str(_free_port()),
    }
    specs = read_launch(LAUNCH, values).specs
    lines = _Lines()
    runner = GraphRunner(specs, log=None, on_line=lines, cwd=tmp_path)
    runner.start()
    # the supervision loop (respawns happen in poll), as `bench` / `ros2 launch` run it
    result: list[str] = []
    watcher = threading.Thread(target=lambda: result.append(runner.wait()), daemon=True)
    watcher.start()
    kills: dict[str, tuple[float, int]] = {}
    try:
        first = lines.wait('programme', r'step \d/\d+ .*settled after', 0.0, 120.0)
        assert first, [ln for _, n, ln in lines.lines if n in ('programme', 'rig')][-20:]
        for victim in ('simulator', 'estimator', 'recorder', 'live', 'rig'):
            time.sleep(rng.uniform(0.5, 2.5))  # a random moment within the running step
            if victim == 'rig':
                assert _wait_running(lines, 90.0), 'the motor never ran'
            assert not result, result
            kill_t, kill_ns = time.monotonic(), time.time_ns()
            os.kill(runner.pids()[victim], signal.SIGKILL)
            kills[victim] = (kill_t, kill_ns)
            ready = {s.name: s.ready for s in specs}[victim]
            if victim == 'rig':
                dt = _motor_stop_after(lines, kill_t)
                # device watchdog + one stats period (the line that shows it) + 50 ms
                assert dt <= WATCHDOG_S + STATS_S + 0.05, f'motor ran {dt:.3f} s after the kill'
            back = lines.wait(victim, ready or '.', kill_t, 45.0)
            assert back is not None, f'{victim} did not come back: {lines.of(victim)[-5:]}'
            if victim == 'rig':
                assert back - kill_t >= RIG_RESPAWN_MIN_DELAY_S
            assert runner.restarts()[victim] == 1
        # the rig came back disarmed; the programme re-armed it and the sweep goes on
        assert lines.wait(
            'programme', r'rig node \(re\)activated: re-arming', kills['rig'][0], 60.0
        )
        # last, the controller: the rig node's command watchdog (or the graph's stop) stops it
        time.sleep(rng.uniform(0.3, 1.0))
        assert _wait_running(lines, 90.0), 'the motor did not run again after the rig restart'
        kill_t = time.monotonic()
        os.kill(runner.pids()['programme'], signal.SIGKILL)
        watcher.join(30.0)
        assert result, 'the graph did not stop after the controller died'
        state = result[0]
        assert state.startswith('programme exited with status -9'), state
        dt = _motor_stop_after(lines, kill_t)
        assert dt <= WATCHDOG_S + STATS_S + 0.05, f'motor ran {dt:.3f} s after the controller'
    finally:
        codes = runner.stop()
    assert codes['rig'] == 0  # stopped first and cleanly at the end

    # simulator and estimator published again after their respawn: their next reports
    for name, pattern in (('simulator', r'simulating at'), ('estimator', r'comparing ')):
        assert len([ln for _, ln in lines.of(name) if re.search(pattern, ln)]) >= 2, name
    # the programme reported the disturbed step (the rig's death and return)
    disturbed = [ln for _, ln in lines.of('programme') if 'disturbed:' in ln]
    assert any('rig node (re)activated' in ln for ln in disturbed), disturbed

    # the killed recorder's bag: recovered, readable, at most flush_interval_s lost
    from flapwing_rig.bags.info import summarize_bag

    bags = sorted(tmp_path.glob('rosbag2_*'))
    assert len(bags) >= 2, bags  # the killed one and the respawned recorder's
    killed = bags[0]
    rec = subprocess.run(
        [str(REPO / 'install' / 'flapwing_rig' / 'lib' / 'flapwing_rig' / 'recover'),
         str(killed)],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert rec.returncode == 0, rec.stdout + rec.stderr
    summary = summarize_bag(killed)
    assert summary.message_count > 0
    lost_s = (kills['recorder'][1] - summary.end_ns) / 1e9
    # flush interval plus 0.5 s: the writer thread's queue and scheduling on the loaded VM
    assert lost_s <= FLUSH_INTERVAL_S + 0.5, f'{lost_s:.2f} s before the kill lost'
