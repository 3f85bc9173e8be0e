"""``freq_sweep``: step the flapping motor through frequencies and record mean thrust per step.

The paper's Fig. 8 experiment on the bench: for each frequency the tool commands FREQUENCY mode
with a ramp on ``rig/motor_command`` (re-sent every ``--refresh-period``, faster than the rig
node's command watchdog), waits on ``rig/cycle`` for a *settled* cycle within ``--tolerance`` of
the set-point, then averages ``--dwell-cycles`` settled cycles. At the end it sends STOP, prints
a table (and optionally writes JSON/CSV) and exits. A step during which the rig node went away
(and came back disarmed: it is re-armed), rig/cycle stopped, or a cycle left the band after
settling is reported as disturbed (``step I/N ... disturbed: why``, ``disturbed`` in the JSON).

Progress lines all start with ``step I/N f=F.FF Hz`` (a progress display parses them)::

    step 1/3 f=3.00 Hz settling
    step 1/3 f=3.00 Hz settled after 1.62 s
    step 1/3 f=3.00 Hz cycle 2/5 thrust 0.07213 N
    step 1/3 f=3.00 Hz done: mean thrust 0.07209 N (std 0.00011 N, 5 cycles, 3.000 Hz)

Examples::

    ros2 run flapwing_rig freq_sweep --frequencies 2,4,6,8 --dwell-cycles 10 --json sweep.json
    ros2 run flapwing_rig freq_sweep --frequencies 3,5 --ros-args -r __ns:=/flapwing
    ros2 run flapwing_rig freq_sweep --start 2 --stop 8 --step 1 --csv sweep.csv

Exit status: 0 every step measured; 1 some step did not settle within ``--settle-timeout``
(the others are still reported); 2 bad options; 3 no rig node found; 130 interrupted (the motor
was stopped).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import signal
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

__all__ = ['StepResult', 'build_parser', 'main', 'parse_frequencies']

STOP, FREQUENCY = 0, 2  # flapwing_msgs/MotorCommand constants
# Arming STOPs at the start and the time they are spread over [s] (see main).
ARMING_STOPS = 5
ARMING_S = 0.5


@dataclass
class StepResult:
    """One step of the sweep.

    Attributes:
        step: 1-based step number.
        frequency_cmd_hz: Commanded frequency [Hz].
        frequency_hz: Mean measured frequency over the dwell cycles [Hz] (NaN if none).
        mean_thrust_n: Mean of the dwell cycles' mean thrust [N].
        thrust_std_n: Standard deviation of those cycle means [N] (0 for one cycle).
        mean_lift_n: Mean of the dwell cycles' mean lift [N].
        thrust_amplitude_n: Mean thrust amplitude of the dwell cycles [N].
        cycles: Dwell cycles averaged.
        settle_s: Time from the step's command to its first settled cycle [s] (NaN if never).
        ok: Whether the step settled and completed its dwell.
        disturbed: Whether something interrupted the step (the rig node went away or came
            back, rig/cycle stopped, or a cycle fell out of the band after settling).
        disturbances: What was seen, in order (one line each).
    """

    step: int
    frequency_cmd_hz: float
    frequency_hz: float = math.nan
    mean_thrust_n: float = math.nan
    thrust_std_n: float = math.nan
    mean_lift_n: float = math.nan
    thrust_amplitude_n: float = math.nan
    cycles: int = 0
    settle_s: float = math.nan
    ok: bool = False
    disturbed: bool = False
    disturbances: list[str] = field(default_factory=list)


@dataclass
class _Step:
    result: StepResult
    started: float
    settled_at: float = math.nan
    cycles: list[Any] = field(default_factory=list)


def parse_frequencies(args: argparse.Namespace) -> list[float]:
    """Frequencies from ``--frequencies`` or ``--start/--stop/--step`` (inclusive stop).

    Raises:
        ValueError: Missing, contradictory or non-positive values (message names the option).
    """
    if args.frequencies is not None:
        if args.start is not None or args.stop is not None:
            msg = '--frequencies cannot be combined with --start/--stop/--step'
            raise ValueError(msg)
        try:
            freqs = [float(v) for v in args.frequencies.split(',') if v.strip()]
        except ValueError:
            msg = f'--frequencies {args.frequencies!r} is not a comma-separated list of numbers'
            raise ValueError(msg) from None
    elif args.start is not None and args.stop is not None:
        if args.step <= 0:
            msg = f'--step {args.step} must be > 0'
            raise ValueError(msg)
        n = math.floor((args.stop - args.start) / args.step + 1e-9)
        if n < 0:
            msg = f'--stop {args.stop} is below --start {args.start}'
            raise ValueError(msg)
        freqs = [round(args.start + k * args.step, 9) for k in range(n + 1)]
    else:
        msg = 'give --frequencies F1,F2,... or --start A --stop B [--step C]'
        raise ValueError(msg)
    if not freqs:
        msg = '--frequencies is empty'
        raise ValueError(msg)
    bad = [f for f in freqs if not (math.isfinite(f) and f > 0)]
    if bad:
        msg = f'frequencies must be > 0 Hz, got {bad}'
        raise ValueError(msg)
    return freqs


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface (ROS arguments after ``--ros-args`` are handled by rclpy)."""
    p = argparse.ArgumentParser(
        prog='freq_sweep',
        description=(__doc__ or '').split('\n\n')[0],
        epilog='Namespace and remapping: append --ros-args -r __ns:=/flapwing (topics are '
        'relative: rig/motor_command, rig/cycle).',
    )
    g = p.add_argument_group('frequencies (one of)')
    g.add_argument('--frequencies', help='comma-separated list [Hz], e.g. 2,3,4')
    g.add_argument('--start', type=float, help='first frequency [Hz]')
    g.add_argument('--stop', type=float, help='last frequency [Hz] (inclusive)')
    g.add_argument('--step', type=float, default=1.0, help='increment [Hz] (default 1)')
    p.add_argument(
        '--dwell-cycles', type=int, default=10, help='settled cycles averaged per step (10)'
    )
    p.add_argument(
        '--settle-timeout',
        type=float,
        default=20.0,
        help='longest wait for the first settled cycle of a step [s] (20)',
    )
    p.add_argument('--ramp', type=float, default=2.0, help='frequency ramp [Hz/s] (2)')
    p.add_argument(
        '--tolerance',
        type=float,
        default=0.03,
        help='settled cycles must be within this fraction of the set-point (0.03)',
    )
    p.add_argument(
        '--refresh-period',
        type=float,
        default=0.05,
        help='re-send the command this often [s]; must beat the rig watchdog (0.05)',
    )
    p.add_argument('--wait-rig', type=float, default=10.0, help='wait for the rig node [s] (10)')
    p.add_argument('--json', type=Path, help='write the results as JSON')
    p.add_argument('--csv', type=Path, help='write the results as CSV')
    return p


def _check(args: argparse.Namespace) -> None:
    checks = (
        ('--dwell-cycles', args.dwell_cycles, 1, 100_000),
        ('--settle-timeout', args.settle_timeout, 0.1, 1e6),
        ('--ramp', args.ramp, 1e-3, 1e4),
        ('--tolerance', args.tolerance, 1e-4, 1.0),
        ('--refresh-period', args.refresh_period, 0.005, 10.0),
        ('--wait-rig', args.wait_rig, 0.0, 1e6),
    )
    for name, value, lo, hi in checks:
        if not lo <= value <= hi:
            msg = f'{name} {value} is outside [{lo:g}, {hi:g}]'
            raise ValueError(msg)


def _table(results: list[StepResult]) -> str:
    head = (
        f'{"step":>4}  {"f_cmd [Hz]":>10}  {"f [Hz]":>8}  {"thrust [N]":>11}  {"std [N]":>9}  '
        f'{"lift [N]":>9}  {"cycles":>6}  {"settle [s]":>10}  ok'
    )
    rows = [head, '-' * len(head)]
    rows.extend(
        f'{r.step:>4}  {r.frequency_cmd_hz:>10.3f}  {r.frequency_hz:>8.3f}  '
        f'{r.mean_thrust_n:>11.5f}  {r.thrust_std_n:>9.5f}  {r.mean_lift_n:>9.5f}  '
        f'{r.cycles:>6}  {r.settle_s:>10.2f}  {"yes" if r.ok else "NO"}'
        for r in results
    )
    return '\n'.join(rows)


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _write(results: list[StepResult], args: argparse.Namespace, freqs: list[float]) -> None:
    rows = [asdict(r) for r in results]
    if args.json is not None:
        doc = {
            'frequencies_hz': freqs,
            'dwell_cycles': args.dwell_cycles,
            'ramp_hz_per_s': args.ramp,
            'tolerance': args.tolerance,
            'steps': [{k: _jsonable(v) for k, v in row.items()} for row in rows],
        }
        args.json.write_text(json.dumps(doc, indent=2) + '\n')
    if args.csv is not None:
        with args.csv.open('w', newline='') as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ['step'])
            writer.writeheader()
            writer.writerows(rows)


class _InterruptedError(Exception):
    """SIGINT/SIGTERM during the sweep."""


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    del signum, frame
    raise _InterruptedError


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run flapwing_rig freq_sweep``; returns the exit status."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    args_in = list(sys.argv[1:] if argv is None else argv)
    own_args = rclpy.utilities.remove_ros_args(['freq_sweep', *args_in])[1:]
    parser = build_parser()
    args = parser.parse_args(own_args)
    try:
        freqs = parse_frequencies(args)
        _check(args)
    except ValueError as err:
        parser.print_usage(sys.stderr)
        print(f'freq_sweep: error: {err}', file=sys.stderr)
        return 2
    # Our own signal handling: the motor must get a STOP before the ROS context goes away.
    from flapwing_sim.ros_common import init_ros

    init_ros(args=['freq_sweep', *args_in], signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, _raise_interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _run(args, freqs)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        rclpy.try_shutdown()


def _run(args: argparse.Namespace, freqs: list[float]) -> int:
    import rclpy
    from flapwing_msgs.msg import CycleMetrics, MotorCommand
    from rclpy.executors import SingleThreadedExecutor

    from flapwing_sim.ros_common import cycle_qos

    node = rclpy.create_node('freq_sweep')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    pub = node.create_publisher(MotorCommand, 'rig/motor_command', cycle_qos())
    inbox: list[Any] = []
    node.create_subscription(CycleMetrics, 'rig/cycle', inbox.append, cycle_qos())
    # A rig node that crashed and was restarted (graph runner respawn) comes back disarmed; its
    # activation shows here at once, while DDS may list the dead node's subscription until its
    # lease expires (so the subscription count does not drop).
    from lifecycle_msgs.msg import TransitionEvent

    activations: list[Any] = []

    def on_transition(ev: Any) -> None:
        if ev.goal_state.id == 3:  # lifecycle_msgs/State PRIMARY_STATE_ACTIVE
            activations.append(ev)

    node.create_subscription(TransitionEvent, 'rig/transition_event', on_transition, 10)
    command = MotorCommand(mode=STOP)
    results: list[StepResult] = []
    n = len(freqs)
    status = 0

    def send(mode: int, value: float = 0.0, ramp: float = 0.0) -> None:
        command.mode, command.value, command.ramp_rate = mode, float(value), float(ramp)
        command.header.stamp = node.get_clock().now().to_msg()
        pub.publish(command)

    def spin_for(seconds: float, refresh: bool) -> None:
        deadline = time.monotonic() + seconds
        while True:
            executor.spin_once(timeout_sec=max(0.0, min(0.01, deadline - time.monotonic())))
            if refresh and time.monotonic() - last_sent[0] >= args.refresh_period:
                send(command.mode, command.value, command.ramp_rate)
                last_sent[0] = time.monotonic()
            if time.monotonic() >= deadline:
                return

    last_sent = [time.monotonic()]
    try:
        topic = node.resolve_topic_name('rig/motor_command')
        deadline = time.monotonic() + args.wait_rig
        while pub.get_subscription_count() == 0 or node.count_publishers('rig/cycle') == 0:
            if time.monotonic() > deadline:
                print(
                    f'freq_sweep: no rig node on {topic} / rig/cycle after {args.wait_rig:g} s '
                    '(is it running and configured, in this namespace?)',
                    file=sys.stderr,
                )
                return 3
            executor.spin_once(timeout_sec=0.05)
        print(f'freq_sweep: {n} steps on {topic}: {", ".join(f"{f:g}" for f in freqs)} Hz')
        # The rig starts disarmed, and is disarmed by every stop it did not command (watchdog,
        # trips, reconnects): a STOP command arms it (docs/rig-node.md, MotorCommand.msg).
        # Sent ARMING_STOPS times over ARMING_S: our publisher sees the rig's subscription
        # before the rig's side has matched our publisher, and a sample sent in between is lost
        # (seen on a loaded machine: the whole first step rejected as disarmed). STOP is
        # idempotent, so the repeats cost nothing.
        for _ in range(ARMING_STOPS):
            send(STOP)
            spin_for(ARMING_S / ARMING_STOPS, refresh=False)
        for i, f in enumerate(freqs, start=1):
            tag = f'step {i}/{n} f={f:.2f} Hz'
            if results and not results[-1].ok:
                # The rig may have stopped the motor in the failed step (a trip disarms it):
                # STOP re-arms it, so the remaining steps are still measured.
                send(STOP)
                spin_for(0.05, refresh=False)
            step = _Step(StepResult(i, f), started=time.monotonic())
            inbox.clear()
            activations.clear()
            send(FREQUENCY, f, args.ramp)
            last_sent[0] = time.monotonic()
            print(f'{tag} settling', flush=True)
            dwell_limit = math.inf
            last_cycle = time.monotonic()
            # from standstill the ramp takes f/ramp to reach the set-point, then a cycle
            spin_up_s = f / args.ramp if args.ramp > 0 else 0.0
            rig_up = True
            stalled = False

            def disturb(why: str, step: _Step = step, tag: str = tag) -> None:
                step.result.disturbed = True
                step.result.disturbances.append(why)
                print(f'{tag} disturbed: {why}', flush=True)

            while len(step.cycles) < args.dwell_cycles:
                spin_for(0.01, refresh=True)
                now = time.monotonic()
                # A crashed rig node (restarted by the graph runner) comes back disarmed: see it
                # go and come back, and re-arm it with STOP before the set-point again.
                up = pub.get_subscription_count() > 0
                if rig_up and not up:
                    disturb('rig node gone (no subscriber on rig/motor_command)')
                if (up and not rig_up) or activations:
                    activations.clear()
                    disturb('rig node (re)activated: re-arming (STOP) and commanding the step')
                    for _ in range(ARMING_STOPS):
                        send(STOP)
                        spin_for(ARMING_S / ARMING_STOPS, refresh=False)
                    send(FREQUENCY, f, args.ramp)
                    last_sent[0] = time.monotonic()
                rig_up = up
                if inbox:
                    last_cycle = now
                elif not stalled and now - last_cycle > spin_up_s + 2.0 / f + 1.0:
                    # No cycles: the motor does not turn. A stop the programme did not command
                    # (a trip, a restarted rig node) leaves the rig disarmed: STOP re-arms it and
                    # the step is commanded again, once per step (as between steps: a trip that
                    # repeats is not overridden again and again).
                    disturb(f'no rig/cycle for {now - last_cycle:.1f} s (motor stopped?)')
                    stalled = True
                    for _ in range(ARMING_STOPS):
                        send(STOP)
                        spin_for(ARMING_S / ARMING_STOPS, refresh=False)
                    send(FREQUENCY, f, args.ramp)
                    last_sent[0] = time.monotonic()
                for msg in inbox:
                    near = abs(msg.frequency - f) <= args.tolerance * f
                    if not (msg.settled and near):
                        if not math.isnan(step.settled_at) and not step.result.disturbed:
                            disturb(
                                f'cycle out of the band after settling (f={msg.frequency:.3f} Hz)'
                            )
                        continue
                    if math.isnan(step.settled_at):
                        step.settled_at = now
                        step.result.settle_s = now - step.started
                        # The dwell should take dwell_cycles periods; allow 3x plus 2 s.
                        dwell_limit = now + 3.0 * args.dwell_cycles / f + 2.0
                        print(f'{tag} settled after {step.result.settle_s:.2f} s', flush=True)
                    step.cycles.append(msg)
                    print(
                        f'{tag} cycle {len(step.cycles)}/{args.dwell_cycles} '
                        f'thrust {msg.mean_thrust:.5f} N',
                        flush=True,
                    )
                    if len(step.cycles) >= args.dwell_cycles:
                        break
                inbox.clear()
                if math.isnan(step.settled_at) and now - step.started > args.settle_timeout:
                    print(
                        f'{tag} NOT settled within {args.settle_timeout:g} s; skipped',
                        flush=True,
                    )
                    break
                if now > dwell_limit:
                    print(f'{tag} dwell incomplete: {len(step.cycles)} cycles', flush=True)
                    break
            r = step.result
            if step.cycles:
                thrusts = [c.mean_thrust for c in step.cycles]
                r.cycles = len(step.cycles)
                r.frequency_hz = statistics.fmean(c.frequency for c in step.cycles)
                r.mean_thrust_n = statistics.fmean(thrusts)
                r.thrust_std_n = statistics.pstdev(thrusts) if len(thrusts) > 1 else 0.0
                r.mean_lift_n = statistics.fmean(c.mean_lift for c in step.cycles)
                r.thrust_amplitude_n = statistics.fmean(c.thrust_amplitude for c in step.cycles)
            r.ok = r.cycles >= args.dwell_cycles
            results.append(r)
            if r.ok:
                print(
                    f'{tag} done: mean thrust {r.mean_thrust_n:.5f} N (std {r.thrust_std_n:.5f} '
                    f'N, {r.cycles} cycles, {r.frequency_hz:.3f} Hz)',
                    flush=True,
                )
            else:
                status = 1
    except _InterruptedError:
        print('freq_sweep: interrupted; stopping the motor', file=sys.stderr, flush=True)
        status = 130
    finally:
        send(STOP)
        # Give the reliable publisher time to deliver the STOP before the node goes.
        with_deadline = time.monotonic() + 0.3
        while time.monotonic() < with_deadline:
            executor.spin_once(timeout_sec=0.02)
        print('freq_sweep: motor STOP sent', flush=True)
        node.destroy_node()
        executor.shutdown(timeout_sec=1.0)
    if results:
        print(_table(results), flush=True)
        hit = [r for r in results if r.disturbed]
        if hit:
            print('disturbed steps: ' + '; '.join(
                f'{r.step} ({r.frequency_cmd_hz:g} Hz): {r.disturbances[0]}' for r in hit),
                flush=True)  # fmt: skip
        _write(results, args, freqs)
    return status


if __name__ == '__main__':
    sys.exit(main())
