"""Crashed nodes: the graph runner restarts them with back-off and a bound (issue 32 item 4).

The seeded chaos run of the whole bench graph is ``tests/e2e/chaos_scenario.py``: not yet
collected (see its docstring).
"""

from __future__ import annotations

import io
import re

from flapwing_rig.graph import (
    RIG_RESPAWN_MIN_DELAY_S,
    GraphRunner,
    ProcessSpec,
    respawn_delay_s,
)

WATCHDOG_S = 0.5  # device and node watchdogs of the chaos graph (the demo's values)


def _echo(name: str, *extra: str, **kw: object) -> ProcessSpec:
    args = (f'/fw_respawn/{name}', '--type', 'std_msgs/msg/String', *extra)
    return ProcessSpec(name=name, package='flapwing_rig', executable='echo', args=args, **kw)  # type: ignore[arg-type]


def test_respawn_backs_off_and_a_storm_ends_the_graph() -> None:
    log = io.StringIO()
    specs = [
        _echo('owner', stop_first=True),
        # exits 1 after 0.3 s without a message: a crash loop
        _echo(
            'crashy', '--timeout', '0.3', respawn=True, respawn_delay=0.2, respawn_max_retries=3
        ),
    ]
    runner = GraphRunner(specs, log=log)
    runner.start()
    try:
        state = runner.wait(timeout_s=60.0)
    finally:
        codes = runner.stop()
    assert 'crashy exited with status 1 after 3 restarts (respawn limit 3 reached' in state
    assert runner.restarts()['crashy'] == 3
    text = log.getvalue()
    # each restart logged, the delay doubling from respawn_delay
    for k, delay in enumerate((0.2, 0.4, 0.8), start=1):
        assert f'crashy exited with status 1; restart {k} of 3 in {delay:.1f} s' in text, text
        assert re.search(rf'crashy restarted \(restart {k}, pid \d+\)', text)
    gaps = [b[0] - a[0] for a, b in zip(runner.respawns, runner.respawns[1:], strict=False)]
    # between two restarts: the process's 0.3 s of life plus the next, doubled delay
    assert gaps[0] >= 0.3 + 0.4
    assert gaps[1] >= 0.3 + 0.8
    assert codes['owner'] == 0  # the survivor was stopped cleanly


def test_rig_is_never_respawned_before_the_device_watchdog() -> None:
    rig = ProcessSpec(name='rig', package='p', executable='rig', stop_first=True, respawn=True,
                      respawn_delay=0.0)  # fmt: skip
    assert respawn_delay_s(rig, 0) >= RIG_RESPAWN_MIN_DELAY_S > WATCHDOG_S
    other = ProcessSpec(name='x', package='p', executable='x', respawn=True, respawn_delay=0.0)
    assert respawn_delay_s(other, 0) == 0.0
