"""``calibrate``: guided calibration of the bench's load cell, flap sensor and motor map.

Runs against a running ``rig`` node (lifecycle *active*) in this namespace, on its raw counts
(``rig/raw``). The motor is stopped and the rig disarmed (``rig/stop``) before the load steps,
and a load step is refused while the device reports its motor driver enabled. Steps (the plan,
``--plan FILE``, default config/calibration_plan.yaml; docs/bench-hardware.md):

1. **zero**: no load, ``zero_dwell_s`` of raw counts: offsets and noise per channel;
2. **loads**: each known load of the plan (masses with the local g, or forces): the operator is
   told what to hang and confirms with Enter (``--yes``: no prompts, an automated rig;
   ``--load-file PATH``: the virtual bench's load file is written instead); each step waits
   until the counts have settled (:class:`flapwing_rig.calibration.SettleDetector`), then
   averages ``dwell_s``;
3. **fit**: scales, the 2x2 cross-talk matrix, offsets and drift by least squares over every
   point, with standard errors, residuals in % of full scale, nonlinearity and hysteresis, and
   warnings for outliers (a plan that cannot determine the matrix is refused up front);
4. **flap** (if the plan has ``flap:``, not ``--skip-flap``): the wing held at its two stroke
   stops gives the flap scale and offset;
5. **motor** (if the plan has ``motor:``, not ``--skip-motor``; the motor runs): the steady
   frequency at a few voltages gives the feed-forward map (``motor_hz_per_v``,
   ``motor_deadband_v``); then STOP and the rig is disarmed again.

The result, ``--out FILE`` (default ``calibration.yaml``; never overwritten without ``--force``),
holds the date and time, the device identity (HELLO: model, firmware, device id), the plan, every
point, the fits with standard errors and the residuals, a ``calibration:`` mapping with the rig
node's parameter names and an ``uncertainty:`` mapping of the same names. Load it with the rig
node's ``calibration_file`` parameter. ``--check FILE`` re-measures the plan's loads (after a
fresh zero) and reports each error against FILE in % of full scale.

Examples::

    ros2 run flapwing_rig calibrate --out calibration.yaml --ros-args -r __ns:=/flapwing
    ros2 run flapwing_rig calibrate --plan my_plan.yaml --yes --load-file /tmp/load.json
    ros2 run flapwing_rig calibrate --check calibration.yaml --ros-args -r __ns:=/flapwing

Exit status: 0 done (check: every error within ``--tolerance``); 1 check outside tolerance;
2 bad options, plan or file (or ``--out`` exists); 3 no active rig node; 4 a step was refused or
failed (motor running, counts not settling, no data); 130 interrupted (motor stopped).
"""

from __future__ import annotations

import argparse
import collections
import datetime
import functools
import math
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from flapwing_rig.calibration import (
    FlapFit,
    LoadFit,
    MotorFit,
    Plan,
    Point,
    SettleDetector,
    ZeroFit,
    fit_flap,
    fit_loads,
    fit_motor,
    fit_zero,
    forces_from_counts,
    load_plan,
    parse_plan,
    read_calibration_file,
)
from flapwing_rig.devices.applied_load import AppliedLoad, write_applied_load
from flapwing_rig.errors import CalibrationError
from flapwing_rig.protocol import Status

__all__ = ['build_parser', 'main', 'run']

STOP, VOLTAGE = 0, 1  # flapwing_msgs/MotorCommand constants
_MOTOR_ENABLED = int(Status.MOTOR_ENABLED)
_TARED = int(Status.TARED)
_SATURATION = int(Status.SATURATION_X | Status.SATURATION_Z)
_U32 = 1 << 32
LAG_WINDOW_S = 10.0
"""Receptions over which the smallest delivery lag is taken [s] (RigLink.generated_after)."""
CHANGE_SE = 8.0
"""A step whose load differs from the previous one settles only on counts that differ from the
previous step's mean by more than this many standard errors (plus 1 count) on some channel."""
LOAD_LATENCY_S = 0.1
"""Samples taken this long after a load was applied count [s]: the virtual rig polls its load
file every 20 ms of device time; the margin also covers the smallest delivery latency (batches
of 4 ms, the rig's 10 ms polls), which :meth:`RigLink.generated_after` cannot see."""


class _InterruptedError(Exception):
    pass


class StepError(RuntimeError):
    """A step was refused or failed (exit status 4)."""


class NoRigError(RuntimeError):
    """No active rig node answers (exit status 3)."""


def _default_plan() -> Path:
    here = Path(__file__).resolve().parents[2] / 'config' / 'calibration_plan.yaml'
    if here.is_file():
        return here
    from ament_index_python.packages import get_package_share_directory

    share = Path(get_package_share_directory('flapwing_rig'))
    return share / 'config' / 'calibration_plan.yaml'


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(
        prog='calibrate',
        description=__doc__.split('\n\n')[0] if __doc__ else None,
        epilog='ROS arguments after --ros-args (e.g. -r __ns:=/flapwing). See '
        'docs/bench-hardware.md, Calibration.',
    )
    p.add_argument('--plan', type=Path, help='plan file (default: config/calibration_plan.yaml)')
    p.add_argument('--out', type=Path, default=Path('calibration.yaml'), help='file to write')
    p.add_argument(
        '--force',
        action='store_true',
        help='overwrite --out; --check: accept a file from another device',
    )
    p.add_argument(
        '--yes', action='store_true', help='no prompts (an automated rig applies the loads)'
    )
    p.add_argument(
        '--load-file',
        type=Path,
        help="automated loads: write each step's load to this JSON file (the virtual rig's "
        'device.virtual.load_file, virtual_rig/emulated_mcu --load-file); implies --yes',
    )
    p.add_argument(
        '--check',
        type=Path,
        metavar='FILE',
        help="re-measure the plan's loads and report the error against FILE",
    )
    p.add_argument(
        '--tolerance',
        type=float,
        default=0.5,
        help='--check: largest error [%% of full scale] (default 0.5)',
    )
    p.add_argument('--local-g', type=float, help='local gravity [m/s^2] (overrides the plan)')
    p.add_argument('--skip-flap', action='store_true', help='skip the flap-angle step')
    p.add_argument('--skip-motor', action='store_true', help='skip the motor step')
    p.add_argument(
        '--settle-timeout',
        type=float,
        default=20.0,
        help='a step not settled after this long fails [s] (default 20)',
    )
    p.add_argument(
        '--wait-rig',
        type=float,
        default=15.0,
        help='wait this long for an active rig node [s] (default 15)',
    )
    p.add_argument('--rig-name', default='rig', help="the rig node's name (default rig)")
    p.add_argument(
        '--tach-pulses-per-cycle',
        type=int,
        default=1,
        help="tachometer pulses per flap cycle (the rig's calibration.tach_pulses_per_cycle)",
    )
    return p


# ---------------------------------------------------------------------------------------------
# The link to the rig node
# ---------------------------------------------------------------------------------------------
class RigLink:
    """Topics and services of the rig node that the calibration uses.

    Args:
        node: The tool's node (in the rig's namespace).
        executor: Executor spinning ``node``.
        rig_name: The rig node's name.
    """

    def __init__(self, node: Any, executor: Any, rig_name: str = 'rig') -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from flapwing_msgs.msg import MotorCommand
        from lifecycle_msgs.srv import GetState
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import Trigger

        from flapwing_sim.ros_common import cycle_qos, sample_qos

        self.node, self.executor = node, executor
        self.rows: collections.deque[tuple[float, ...]] = collections.deque()
        self.device: dict[str, str] = {}
        self.motor: dict[str, str] = {}
        ns = node.get_namespace().rstrip('/')
        self._fqn = f'{ns}/{rig_name}'
        self._last_us: int | None = None
        self.lag_min_s = math.inf  # smallest reception - device time [s] over LAG_WINDOW_S
        self._lags: collections.deque[tuple[float, float]] = collections.deque()
        self.last_mean = np.full(11, math.nan)  # of the last step's rows
        self._wrap = 0
        self._subs = [
            node.create_subscription(
                Float64MultiArray, f'{rig_name}/raw', self._on_raw, sample_qos(4096)
            ),
            node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10),
        ]
        self._get_state = node.create_client(GetState, f'{rig_name}/get_state')
        self._stop = node.create_client(Trigger, f'{rig_name}/stop')
        self._cmd = node.create_publisher(MotorCommand, f'{rig_name}/motor_command', cycle_qos())
        self._get_state_type, self._trigger = GetState, Trigger
        self._msg = MotorCommand()

    def close(self) -> None:
        """Destroy the subscriptions, clients and publisher (the rig stops building rig/raw)."""
        for sub in self._subs:
            self.node.destroy_subscription(sub)
        self.node.destroy_client(self._get_state)
        self.node.destroy_client(self._stop)
        self.node.destroy_publisher(self._cmd)
        self._subs = []

    def _on_raw(self, msg: Any) -> None:
        from flapwing_rig.conversions import raw_rows

        now = time.monotonic()
        self.rows.extend((*row, now) for row in raw_rows(msg))

    def _on_diag(self, msg: Any) -> None:
        for status in msg.status:
            if status.name == f'{self._fqn}: device':
                self.device = {kv.key: kv.value for kv in status.values}
            elif status.name == f'{self._fqn}: motor':
                self.motor = {kv.key: kv.value for kv in status.values}

    def spin(self, seconds: float, refresh: Callable[[], None] | None = None) -> None:
        """Spin for ``seconds`` (calling ``refresh`` every 50 ms: motor command refresh)."""
        end = time.monotonic() + seconds
        last = -math.inf
        while True:
            now = time.monotonic()
            if refresh is not None and now - last >= 0.05:
                refresh()
                last = now
            if now >= end:
                return
            # always the same timeout: rclpy restarts its ready-callback generator when
            # spin_once's arguments change, which can starve later subscriptions
            self.executor.spin_once(timeout_sec=0.02)

    def call(self, client: Any, request: Any, timeout_s: float) -> Any:
        """Call a service; None when it does not answer in time."""
        if not client.wait_for_service(timeout_sec=timeout_s):
            return None
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=timeout_s)
        return future.result() if future.done() else None

    def wait_active(self, timeout_s: float) -> None:
        """Raise NoRigError unless the rig node is lifecycle-active within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        label = ''
        while time.monotonic() < deadline:
            resp = self.call(self._get_state, self._get_state_type.Request(), 2.0)
            if resp is not None:
                label = resp.current_state.label
                if label == 'active':
                    return
            self.spin(0.2)
        if not label:
            msg = (
                f'no rig node answers on {self._fqn}/get_state after {timeout_s:g} s (is it '
                'running, in this namespace?)'
            )
        else:
            msg = (
                f'the rig node {self._fqn} is {label!r}, not active: configure and activate '
                'it (autostart: true, or ros2 lifecycle set)'
            )
        raise NoRigError(msg)

    def identity(self, timeout_s: float = 5.0) -> dict[str, Any]:
        """The device identity from the rig's /diagnostics (HELLO: model, firmware, id)."""
        deadline = time.monotonic() + timeout_s
        while 'model' not in self.device and time.monotonic() < deadline:
            self.spin(0.1)
        d = self.device
        out: dict[str, Any] = {k: d[k] for k in ('model', 'firmware', 'backend', 'port') if k in d}
        for key in ('device_id', 'protocol_version', 'sample_rate_hz'):
            if key in d:
                try:
                    out[key] = int(d[key])
                except ValueError:
                    out[key] = d[key]
        return out

    def stop_and_disarm(self) -> None:
        """``rig/stop``: the motor stops and the rig is disarmed until a STOP command."""
        resp = self.call(self._stop, self._trigger.Request(), 5.0)
        if resp is None:
            msg = f'{self._fqn}/stop did not answer: cannot make sure the motor is stopped'
            raise StepError(msg)

    def command(self, mode: int, value: float = 0.0, ramp: float = 0.0) -> None:
        """Publish a motor command."""
        m = self._msg
        m.mode, m.value, m.ramp_rate = mode, float(value), float(ramp)
        m.header.stamp = self.node.get_clock().now().to_msg()
        self._cmd.publish(m)

    def now_s(self) -> float:
        """The node clock [s] (the clock of the rig's stamps)."""
        return float(self.node.get_clock().now().nanoseconds) * 1e-9

    def drain(self) -> np.ndarray:
        """Raw rows received since the last call, shape (n, 11).

        Columns: conversions.RAW_FIELDS with the device time (column 0) unwrapped [us], then
        this process's ``time.monotonic()`` at reception [s]. Updates :attr:`lag_min_s`.
        """
        rows = []
        while self.rows:
            rows.append(self.rows.popleft())
        if not rows:
            return np.empty((0, 11))
        a = np.array(rows, dtype=float)
        for i in range(len(a)):
            us = int(a[i, 0])
            if self._last_us is not None and us < self._last_us - _U32 // 2:
                self._wrap += _U32
            self._last_us = us
            a[i, 0] = us + self._wrap
        now = float(a[-1, 10])
        self._lags.append((now, float(np.min(a[:, 10] - a[:, 0] * 1e-6))))
        while self._lags and self._lags[0][0] < now - LAG_WINDOW_S:
            self._lags.popleft()
        self.lag_min_s = min(lag for _, lag in self._lags)
        return a

    def generated_after(self, rows: np.ndarray, t_monotonic: float) -> np.ndarray:
        """The rows the device sampled after ``t_monotonic`` (+ :data:`LOAD_LATENCY_S`).

        A sample is received no earlier than it was taken, so the smallest ``reception -
        device time`` over the last :data:`LAG_WINDOW_S` (:attr:`lag_min_s`, reached by the
        most promptly delivered samples) maps device time onto this clock from above: a sample
        whose device time is at least ``t - lag_min_s`` was taken at ``t`` or later, however far
        behind the delivery is (a backlog in the pty, the rig node or this subscriber), as long
        as some delivery in the window was prompt. The window follows a device clock that runs
        slow (the emulated chip at 0.8x real time). The rig's own stamps cannot tell that:
        after a stall its clock offset is raised and stays raised.
        """
        if not math.isfinite(self.lag_min_s):
            return rows[:0]
        since_s = t_monotonic + LOAD_LATENCY_S - self.lag_min_s
        return rows[rows[:, 0] * 1e-6 >= since_s]


# ---------------------------------------------------------------------------------------------
# Steps
# ---------------------------------------------------------------------------------------------
class Operator:
    """Tells what to do and waits for Enter, or applies loads through the load file."""

    def __init__(self, yes: bool, load_file: Path | None) -> None:
        self.yes = yes or load_file is not None
        self.load_file = load_file

    def apply(self, instruction: str, load: AppliedLoad) -> None:
        """Put a load on the bench (or ask the operator to) and return when it is there."""
        if self.load_file is not None:
            write_applied_load(self.load_file, load)
            print(f'  load file: {instruction}', flush=True)
        elif self.yes:
            print(f'  (automated) {instruction}', flush=True)
        else:
            input(f'  {instruction}, then press Enter ')


def _changed(window: tuple[np.ndarray, np.ndarray, int], previous: np.ndarray) -> bool:
    """Whether a window's mean differs from the previous step's mean by > CHANGE_SE errors."""
    mean, std, n = window
    se = np.sqrt(2.0 * std**2 / max(n, 1))
    return bool(np.any(np.abs(mean - previous) > CHANGE_SE * se + 1.0))


def _halves_agree(rows: np.ndarray, columns: tuple[int, int]) -> bool:
    """Whether the two halves of an average agree (the settling test's tolerance)."""
    lo, hi = columns
    n = len(rows) // 2
    if n < 2:
        return True
    a, b = rows[:n, lo:hi], rows[n:, lo:hi]
    se = np.sqrt(a.var(axis=0, ddof=1) / len(a) + b.var(axis=0, ddof=1) / len(b))
    return bool(np.all(np.abs(a.mean(axis=0) - b.mean(axis=0)) <= 4.0 * se + 40.0))


def _measure(
    link: RigLink,
    label: str,
    dwell_s: float,
    settle_timeout_s: float,
    *,
    load_step: bool,
    previous: np.ndarray | None = None,
    columns: tuple[int, int] = (1, 3),
) -> np.ndarray:
    """Wait for settled counts, then average ``dwell_s``: the rows of the dwell.

    Two guards against counts taken before the change (a subscriber that lags behind on a
    loaded machine sees the previous load's steady counts first): only samples the device took
    after the load was applied count (:meth:`RigLink.generated_after`), and with ``previous``
    (the previous step's mean of ``columns``, when the load differs) a settled window must also
    differ from it by more than :data:`CHANGE_SE` standard errors on some channel.
    """
    applied = time.monotonic()
    det = SettleDetector()
    t0 = time.monotonic()
    waited_for_change = False
    kept: list[np.ndarray] = []
    span = 0.0
    got_any = False
    while True:
        link.spin(0.05)
        rows = link.drain()
        rows = link.generated_after(rows, applied)
        if len(rows):
            got_any = True
            if load_step and np.any(rows[:, 8].astype(np.int64) & _MOTOR_ENABLED):
                msg = (
                    f'refusing the load step {label!r}: the motor is running (the device '
                    'reports its driver enabled); stop it (rig/stop) and run again'
                )
                raise StepError(msg)
            if np.any(rows[:, 8].astype(np.int64) & _SATURATION):
                msg = f'step {label!r}: a load channel is saturated (at the ADC rail): less load'
                raise StepError(msg)
        if not det.settled:
            if len(rows):
                lo, hi = columns
                det.update(list(rows[:, 0] * 1e-6), list(map(tuple, rows[:, lo:hi])))
                window = det.last_window
                stale = previous is not None and window is not None
                if det.settled and stale and not _changed(window, previous):  # type: ignore[arg-type]
                    det = SettleDetector()  # the old load's counts: keep waiting
                    if not waited_for_change:
                        print('  waiting for the counts to change (delivery behind)', flush=True)
                        waited_for_change = True
            if time.monotonic() - t0 > settle_timeout_s:
                why = 'no raw samples (rig/raw)' if not got_any else 'the counts kept moving'
                msg = f'step {label!r} did not settle within {settle_timeout_s:g} s: {why}'
                raise StepError(msg)
            if det.settled:
                print(
                    f'  settled after {time.monotonic() - t0:.2f} s; averaging {dwell_s:g} s',
                    flush=True,
                )
            continue
        if len(rows):
            kept.append(rows)
            all_rows = np.concatenate(kept)
            span = (all_rows[-1, 0] - all_rows[0, 0]) * 1e-6
            if span >= dwell_s:
                if _halves_agree(all_rows, columns):
                    link.last_mean = all_rows.mean(axis=0)
                    return all_rows
                # the counts moved during the average (a change that arrived late): again
                print('  the counts changed while averaging; measuring again', flush=True)
                det = SettleDetector()
                kept = []
                span = 0.0
                t0 = time.monotonic()
                continue
        if time.monotonic() - t0 > settle_timeout_s + 3 * dwell_s + 5.0:
            msg = f'step {label!r}: raw samples stopped arriving'
            raise StepError(msg)


def _point(force: tuple[float, float], rows: np.ndarray, label: str) -> Point:
    return Point.from_samples(force, rows[:, 1:3], rows[:, 0] * 1e-6, label)


def _measure_loads(
    link: RigLink, plan: Plan, op: Operator, args: argparse.Namespace
) -> tuple[ZeroFit, list[Point], bool]:
    n = len(plan.loads) + 1
    print(f'step 1/{n} zero: no load, {plan.zero_dwell_s:g} s', flush=True)
    op.apply('remove every load from the load cell', AppliedLoad())
    rows = _measure(link, 'zero', plan.zero_dwell_s, args.settle_timeout, load_step=True)
    tared = bool(np.any(rows[:, 8].astype(np.int64) & _TARED))
    zero = fit_zero(rows[:, 1:3], rows[:, 0] * 1e-6)
    points = [_point((0.0, 0.0), rows, 'zero')]
    print(
        f'  offsets {zero.offset_counts[0]:.1f}, {zero.offset_counts[1]:.1f} counts; noise '
        f'{zero.noise_counts[0]:.1f}, {zero.noise_counts[1]:.1f} counts rms',
        flush=True,
    )
    last = (0.0, 0.0)
    for i, step in enumerate(plan.loads, start=2):
        print(
            f'step {i}/{n} {step.label}: F = ({step.force_n[0]:.5g}, {step.force_n[1]:.5g}) N',
            flush=True,
        )
        instruction = (
            'remove every load' if step.force_n == (0.0, 0.0) else f'hang {step.label} (only that)'
        )
        op.apply(instruction, AppliedLoad(*step.force_n))
        previous = np.asarray(points[-1].counts) if step.force_n != last else None
        rows = _measure(
            link, step.label, step.dwell_s, args.settle_timeout, load_step=True, previous=previous
        )
        last = step.force_n
        p = _point(step.force_n, rows, step.label)
        points.append(p)
        print(f'  counts {p.counts[0]:.1f}, {p.counts[1]:.1f} ({p.samples} samples)', flush=True)
    return zero, points, tared


def _measure_flap(
    link: RigLink, plan: Plan, op: Operator, args: argparse.Namespace
) -> tuple[FlapFit, list[dict[str, Any]]]:
    assert plan.flap is not None
    f = plan.flap
    means: list[tuple[float, float]] = []
    out: list[dict[str, Any]] = []
    for name, deg in (('upper', f.up_deg), ('lower', f.down_deg)):
        print(f'flap: wing at the {name} stroke stop ({deg:g} deg)', flush=True)
        op.apply(
            f'hold the wing at its {name} stroke stop ({deg:g} deg)', AppliedLoad(flap_deg=deg)
        )
        # the upper stop against the wing's rest angle, the lower one against the upper stop
        previous = np.array([means[-1][0]] if means else [link.last_mean[3]])
        rows = _measure(
            link,
            f'flap {name}',
            f.dwell_s,
            args.settle_timeout,
            load_step=True,
            previous=previous,
            columns=(3, 4),
        )
        c = rows[:, 3]
        mean, se = float(c.mean()), float(c.std(ddof=1) / math.sqrt(len(c)))
        means.append((mean, se))
        out.append(
            {'stop': name, 'flap_deg': deg, 'counts': mean, 'se_counts': se, 'samples': len(c)}
        )
    op.apply('release the wing', AppliedLoad())
    (up, up_se), (down, down_se) = means
    return fit_flap(up, down, f.up_deg, f.down_deg, up_se, down_se), out


def _measure_motor(
    link: RigLink, plan: Plan, op: Operator, tach_per_cycle: int = 1
) -> tuple[MotorFit, list[dict[str, Any]]]:
    assert plan.motor is not None
    m = plan.motor
    if not op.yes:
        input('  motor step: the motor will run; clear the wing and the loads, then press Enter ')
    op.apply('remove every load (the motor runs)', AppliedLoad())
    # A STOP command arms the rig (it was disarmed by rig/stop); repeated: discovery race.
    for _ in range(5):
        link.command(STOP)
        link.spin(0.1)
    out = []
    try:
        for v in m.voltages_v:
            print(f'motor: {v:g} V, settling {m.settle_s:g} s', flush=True)
            refresh = functools.partial(link.command, VOLTAGE, v)
            # Samples the device took from settle_s (plus the ramp at the rig's default 5 V/s)
            # after the command, over dwell_s of device time (RigLink.generated_after: a
            # lagging delivery does not matter); frequency from the tachometer period.
            start = time.monotonic() + m.settle_s + v / 5.0
            deadline = start + m.dwell_s + 30.0
            kept: list[np.ndarray] = []
            span = 0.0
            while time.monotonic() < deadline and span < m.dwell_s:
                link.spin(0.1, refresh=refresh)
                rows = link.drain()
                if time.monotonic() < start:
                    continue
                rows = link.generated_after(rows, start - LOAD_LATENCY_S)
                if len(rows):
                    kept.append(rows)
                    span = (kept[-1][-1, 0] - kept[0][0, 0]) * 1e-6
            period = np.concatenate(kept)[:, 5] if kept else np.empty(0)
            freqs = np.where(period > 0, 1e6 / np.maximum(period, 1.0), 0.0) / tach_per_cycle
            if link.motor.get('trip_reason'):
                msg = f'motor step: the rig stopped the motor ({link.motor["trip_reason"]})'
                raise StepError(msg)
            if not freqs.size:
                msg = f'motor step: no raw samples at {v:g} V within {m.dwell_s + 30:g} s'
                raise StepError(msg)
            f_mean = float(np.mean(freqs))
            out.append(
                {
                    'voltage_v': v,
                    'frequency_hz': f_mean,
                    'std_hz': float(np.std(freqs)),
                    'samples': int(freqs.size),
                }
            )
            print(f'  {f_mean:.4f} Hz', flush=True)
    finally:
        for _ in range(3):
            link.command(STOP)
            link.spin(0.05)
        link.stop_and_disarm()
    fit = fit_motor([p['voltage_v'] for p in out], [p['frequency_hz'] for p in out])
    return fit, out


# ---------------------------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------------------------
def _floats(values: Any) -> Any:
    if isinstance(values, np.ndarray):
        return _floats(values.tolist())
    if isinstance(values, tuple | list):
        return [_floats(v) for v in values]
    if isinstance(values, float | np.floating):
        v = float(values)
        return v if math.isfinite(v) else None
    return values


def calibration_document(
    identity: dict[str, Any],
    plan: Plan,
    zero: ZeroFit,
    points: list[Point],
    fit: LoadFit,
    flap: tuple[FlapFit, list[dict[str, Any]]] | None,
    motor: tuple[MotorFit, list[dict[str, Any]]] | None,
    *,
    tared: bool = False,
) -> dict[str, Any]:
    """The content of ``calibration.yaml``."""
    cal: dict[str, Any] = {
        'load_scale_n_per_count': _floats(fit.load_scale_n_per_count),
        'load_offset_counts': _floats(fit.offset_counts),
        'crosstalk_matrix': _floats(fit.crosstalk_matrix),
    }
    unc: dict[str, Any] = {
        'load_scale_n_per_count': _floats(fit.load_scale_se),
        'load_offset_counts': _floats(fit.offset_se_counts),
        'crosstalk_matrix': _floats(fit.crosstalk_matrix_se),
    }
    doc: dict[str, Any] = {
        'created': datetime.datetime.now().astimezone().isoformat(timespec='seconds'),
        'tool': 'ros2 run flapwing_rig calibrate',
        'device': identity,
        'plan': plan.to_mapping(),
        'zero': {
            'offset_counts': _floats(zero.offset_counts),
            'offset_se_counts': _floats(zero.offset_se_counts),
            'noise_counts': _floats(zero.noise_counts),
            'noise_n': _floats(np.asarray(zero.noise_counts) * fit.load_scale_n_per_count),
            'samples': zero.samples,
            'device_tared': tared,
        },
        'points': [
            {
                **p.to_mapping(),
                'residual_n': _floats(fit.residual_n[i]),
                'residual_pct_fs': _floats(fit.residual_pct_fs[i]),
            }
            for i, p in enumerate(points)
        ],
        'fit': {
            'model': 'c = o + d t + K F per channel (x, z); s = 1/diag(K); M = inv(diag(s) K)',
            'sensitivity_counts_per_n': _floats(fit.sensitivity),
            'sensitivity_se': _floats(fit.sensitivity_se),
            'crosstalk_xz': fit.crosstalk_terms[0],
            'crosstalk_zx': fit.crosstalk_terms[1],
            'crosstalk_terms_se': _floats(fit.crosstalk_terms_se),
            'offset_time_s': fit.offset_time_s,
            'offset_t0_counts': _floats(fit.offset_t0_counts),
            'offset_t0_se_counts': _floats(fit.offset_t0_se_counts),
            'drift_counts_per_s': _floats(fit.drift_counts_per_s),
            'drift_se': _floats(fit.drift_se),
            'sigma_counts': _floats(fit.sigma_counts),
            'dof': fit.dof,
            'full_scale_n': _floats(fit.full_scale_n),
            'nonlinearity_pct_fs': _floats(fit.nonlinearity_pct_fs),
            'hysteresis_pct_fs': _floats(fit.hysteresis_pct_fs),
            'outliers': [
                {'point': i, 'channel': ch, 'studentized': t} for i, ch, t in fit.outliers
            ],
            'warnings': list(fit.warnings),
        },
    }
    if flap is not None:
        ff, stops = flap
        cal['flap_scale_rad_per_count'] = ff.flap_scale_rad_per_count
        cal['flap_offset_counts'] = ff.flap_offset_counts
        unc['flap_scale_rad_per_count'] = ff.flap_scale_se
        unc['flap_offset_counts'] = ff.flap_offset_se
        doc['flap'] = {'stops': stops}
    if motor is not None:
        mf, steps = motor
        cal['motor_hz_per_v'] = mf.motor_hz_per_v
        cal['motor_deadband_v'] = mf.motor_deadband_v
        unc['motor_hz_per_v'] = _floats(mf.motor_hz_per_v_se)
        unc['motor_deadband_v'] = _floats(mf.motor_deadband_se)
        doc['motor'] = {'steps': steps, 'residual_hz': _floats(mf.residual_hz)}
    doc['calibration'] = cal
    doc['uncertainty'] = unc
    return doc


def _report(fit: LoadFit) -> str:
    s, se = fit.load_scale_n_per_count, fit.load_scale_se
    c, cse = fit.crosstalk_terms, fit.crosstalk_terms_se
    lines = [
        'fit (standard errors in brackets):',
        f'  load_scale_n_per_count  x {s[0]:.6e} ({se[0]:.1e})  z {s[1]:.6e} ({se[1]:.1e})',
        f'  cross-talk              xz {c[0]:+.5f} ({cse[0]:.1e})  zx {c[1]:+.5f} ({cse[1]:.1e})',
        '  crosstalk_matrix        ' + ', '.join(f'{v:.6f}' for v in fit.crosstalk_matrix),
        (
            f'  load_offset_counts      x {fit.offset_counts[0]:.1f} '
            f'({fit.offset_se_counts[0]:.1f})  z {fit.offset_counts[1]:.1f} '
            f'({fit.offset_se_counts[1]:.1f})'
        ),
        f'  full scale              x {fit.full_scale_n[0]:.4g} N  z {fit.full_scale_n[1]:.4g} N',
        (
            f'  nonlinearity            x {fit.nonlinearity_pct_fs[0]:.3f} %FS  '
            f'z {fit.nonlinearity_pct_fs[1]:.3f} %FS'
        ),
    ]
    if fit.hysteresis_pct_fs is not None:
        h = fit.hysteresis_pct_fs
        lines.append(f'  hysteresis              x {h[0]:.3f} %FS  z {h[1]:.3f} %FS')
    if fit.drift_counts_per_s is not None:
        d = fit.drift_counts_per_s
        lines.append(f'  drift                   x {d[0]:+.2f}  z {d[1]:+.2f} counts/s')
    lines.append('  residuals [% FS]:')
    for i, r in enumerate(fit.residual_pct_fs):
        lines.append(f'    {i:2d}  x {r[0]:+.4f}  z {r[1]:+.4f}')
    lines.extend(f'WARNING: {w}' for w in fit.warnings)
    return '\n'.join(lines)


def _write(path: Path, doc: dict[str, Any], force: bool) -> None:
    import yaml

    if path.exists() and not force:
        msg = f'{path} exists: not overwritten (use --force)'
        raise CalibrationError(msg)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'.{path.name}.tmp')
    tmp.write_text(
        '# Calibration of the flapwing bench, written by `ros2 run flapwing_rig calibrate`.\n'
        '# Load it with the rig node parameter calibration_file:=THIS_FILE\n'
        + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100)
    )
    tmp.replace(path)


# ---------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------
def _plan(args: argparse.Namespace, check_doc: dict[str, Any] | None) -> Plan:
    if args.plan is None and check_doc is not None:
        stored = dict(check_doc.get('plan') or {})
        stored.pop('source', None)
        stored.pop('flap', None)
        stored.pop('motor', None)
        stored['points'] = [
            {k: v for k, v in p.items() if k != 'force_n'} for p in stored.get('points', [])
        ]
        plan = parse_plan(stored, f'the plan stored in {args.check}')
    else:
        plan = load_plan(args.plan or _default_plan())
    if args.local_g is not None:
        data = plan.to_mapping()
        data['local_g_m_s2'] = args.local_g
        data.pop('source')
        data['points'] = [{k: v for k, v in p.items() if k != 'force_n'} for p in data['points']]
        plan = parse_plan(data, f'{plan.source} with --local-g {args.local_g}')
    return plan


def run(args: argparse.Namespace, node: Any, executor: Any) -> int:
    """The calibration (or the check) with a ready node and executor; returns the exit status."""
    check_doc = None
    try:
        if args.check is not None:
            import yaml

            cal_file = read_calibration_file(args.check)
            check_doc = yaml.safe_load(args.check.read_text())
        elif args.out.exists() and not args.force:
            msg = f'{args.out} exists: not overwritten (use --force)'
            raise CalibrationError(msg)
        plan = _plan(args, check_doc)
    except CalibrationError as err:
        print(f'calibrate: {err}', file=sys.stderr)
        return 2
    link = RigLink(node, executor, args.rig_name)
    op = Operator(args.yes, args.load_file)
    try:
        link.wait_active(args.wait_rig)
        identity = link.identity()
        print(
            f'calibrate: rig {node.get_namespace().rstrip("/")}/{args.rig_name}: device '
            f'{identity.get("model", "?")} firmware {identity.get("firmware", "?")} id '
            f'{identity.get("device_id", "?")}; plan {plan.source}',
            flush=True,
        )
        if check_doc is not None:
            diff = cal_file.identity_mismatch(
                str(identity.get('model')),
                str(identity.get('firmware')),
                identity.get('device_id', -1),
            )
            if diff:
                text = f'{args.check} was measured on another device ({"; ".join(diff)})'
                if not args.force:
                    print(f'calibrate: {text}; --force to check it anyway', file=sys.stderr)
                    return 2
                print(f'calibrate: WARNING: {text}', flush=True)
        link.stop_and_disarm()
        print('calibrate: motor stopped, rig disarmed for the load steps', flush=True)
        zero, points, tared = _measure_loads(link, plan, op, args)
        if check_doc is not None:
            return _check(cal_file.values, zero, points, plan, args.tolerance)
        fit = fit_loads(points, zero_noise=zero)
        print(_report(fit), flush=True)
        flap = None
        if plan.flap is not None and not args.skip_flap:
            flap = _measure_flap(link, plan, op, args)
            ff = flap[0]
            print(
                f'  flap_scale_rad_per_count {ff.flap_scale_rad_per_count:.6e} '
                f'({ff.flap_scale_se:.1e}), flap_offset_counts {ff.flap_offset_counts:.2f} '
                f'({ff.flap_offset_se:.2f})',
                flush=True,
            )
        op.apply('remove every load', AppliedLoad())
        motor = None
        if plan.motor is not None and not args.skip_motor:
            motor = _measure_motor(link, plan, op, args.tach_pulses_per_cycle)
            mf = motor[0]
            print(
                f'  motor_hz_per_v {mf.motor_hz_per_v:.4f} ({mf.motor_hz_per_v_se:.1e}), '
                f'motor_deadband_v {mf.motor_deadband_v:.3f} ({mf.motor_deadband_se:.1e})',
                flush=True,
            )
        if tared:
            print(
                'WARNING: the device was tared: offsets are relative to its tare (the rig '
                'node does not use them while TARED); scales and matrix are unaffected'
            )
        doc = calibration_document(identity, plan, zero, points, fit, flap, motor, tared=tared)
        _write(args.out, doc, args.force)
        print(
            f'calibrate: wrote {args.out} (load it with calibration_file:={args.out})', flush=True
        )
        return 0
    except NoRigError as err:
        print(f'calibrate: {err}', file=sys.stderr)
        return 3
    except (StepError, CalibrationError) as err:
        print(f'calibrate: {err}', file=sys.stderr)
        return 4 if isinstance(err, StepError) else 2
    finally:
        link.close()


def _check(
    values: dict[str, Any], zero: ZeroFit, points: list[Point], plan: Plan, tolerance: float
) -> int:
    scale = values.get('load_scale_n_per_count')
    matrix = values.get('crosstalk_matrix')
    if scale is None or matrix is None:
        print(
            'calibrate: --check: the file has no load_scale_n_per_count / crosstalk_matrix',
            file=sys.stderr,
        )
        return 2
    fs = np.asarray(plan.full_scale_n())
    worst = 0.0
    # The zero at each point: interpolated in time between the unloaded points around it (the
    # load cell drifts; the plan's returns to zero bracket the loads).
    zeros = [p for p in points if p.force_n == (0.0, 0.0)]
    zt = np.array([p.time_s for p in zeros])
    zc = np.array([p.counts for p in zeros])
    del zero
    print('check (against fresh zeros, interpolated in time):')
    for p in points:
        if p.force_n == (0.0, 0.0):
            continue
        offset = [float(np.interp(p.time_s, zt, zc[:, ch])) for ch in range(2)]
        f = forces_from_counts(p.counts, scale, offset, matrix)[0]
        err = 100.0 * (f - np.asarray(p.force_n)) / fs
        worst = max(worst, float(np.max(np.abs(err))))
        print(
            f'  {p.label:28s} applied ({p.force_n[0]:+.5f}, {p.force_n[1]:+.5f}) N  read '
            f'({f[0]:+.5f}, {f[1]:+.5f}) N  error x {err[0]:+.3f} z {err[1]:+.3f} %FS'
        )
    ok = worst <= tolerance
    print(
        f'check: largest error {worst:.3f} % of full scale '
        f'({"within" if ok else "OUTSIDE"} {tolerance:g} %)',
        flush=True,
    )
    return 0 if ok else 1


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    del signum, frame
    raise _InterruptedError


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run flapwing_rig calibrate``; returns the exit status."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from flapwing_sim.ros_common import init_ros

    args_in = list(sys.argv[1:] if argv is None else argv)
    own = rclpy.utilities.remove_ros_args(['calibrate', *args_in])[1:]
    parser = build_parser()
    args = parser.parse_args(own)
    if args.settle_timeout <= 0 or args.wait_rig <= 0 or args.tolerance <= 0:
        parser.error('--settle-timeout, --wait-rig and --tolerance must be positive')
    # Bad input is refused before ROS starts (run() checks the same for in-process callers).
    try:
        if args.check is None and args.out.exists() and not args.force:
            msg = f'{args.out} exists: not overwritten (use --force)'
            raise CalibrationError(msg)
        if args.check is None:
            _plan(args, None)
    except CalibrationError as err:
        print(f'calibrate: {err}', file=sys.stderr)
        return 2
    init_ros(args=['calibrate', *args_in], signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, _raise_interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    node = rclpy.create_node('calibrate')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        return run(args, node, executor)
    except (_InterruptedError, KeyboardInterrupt, EOFError):
        print('calibrate: interrupted: stopping the motor; nothing written', file=sys.stderr)
        try:
            link = RigLink(node, executor, args.rig_name)
            link.command(STOP)
            link.spin(0.1)
        except Exception as err:  # best effort on the way out
            print(f'calibrate: STOP failed: {err}', file=sys.stderr)
        return 130
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
