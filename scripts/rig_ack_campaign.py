"""Measure ``no_ack`` trips over many set-point changes on a corrupted link (issue 15 target).

Runs the rig node in-process on the virtual backend (pty, the serial code path) with
``device.virtual.faults.corrupt_rate`` (default 1 % of the device's frames get one bit flipped,
so ~1 % of ACKs are lost), arms it with STOP (again after any trip, counted) and sends
``--changes`` different VOLTAGE set-points, one every ``--period`` seconds (refreshed at 20 Hz
in between), then prints the
counts from the node's supervisor and the virtual rig: set-points accepted, ACK re-sends,
``no_ack`` trips, frames corrupted. Exit status 0 when no ``no_ack`` trip happened, 1 otherwise.

    python scripts/rig_ack_campaign.py --changes 1000 --corrupt-rate 0.01
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0] if __doc__ else None)
    p.add_argument('--changes', type=int, default=1000, help='set-point changes (default 1000)')
    p.add_argument('--period', type=float, default=0.1, help='time per set-point [s] (0.1)')
    p.add_argument('--corrupt-rate', type=float, default=0.01, help='per frame (0.01)')
    p.add_argument('--rate', type=int, default=500, help='device sample rate [Hz] (500)')
    p.add_argument('--seed', type=int, default=15, help='fault seed (15)')
    args = p.parse_args(argv)
    if os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        print(
            'rig_ack_campaign: source scripts/env.sh first (LOCALHOST discovery)', file=sys.stderr
        )
        return 2
    import rclpy
    from flapwing_msgs.msg import MotorCommand
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from flapwing_rig.nodes.rig import RigNode
    from flapwing_sim.ros_common import cycle_qos

    rclpy.init()
    params = {
        'device.virtual.faults.corrupt_rate': args.corrupt_rate,
        'device.virtual.seed': args.seed,
        'device.virtual.firmware.sample_rate_hz': args.rate,
        'device.virtual.firmware.watchdog_s': 1.0,  # a starved process must not trip it here
        'watchdog_timeout_s': 1.0,
        'link_timeout_s': 3.0,
        'autostart': True,
    }
    node = RigNode(parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    ctl = rclpy.create_node('ack_campaign')
    pub = ctl.create_publisher(MotorCommand, 'rig/motor_command', cycle_qos())
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    ex.add_node(ctl)

    def spin(seconds: float, cmd: MotorCommand | None) -> None:
        end = time.monotonic() + seconds
        next_t = 0.0
        while time.monotonic() < end:
            if cmd is not None and time.monotonic() >= next_t:
                pub.publish(cmd)
                next_t = time.monotonic() + 0.05
            ex.spin_once(timeout_sec=0.005)

    try:
        spin(2.0, None)
        spin(0.3, MotorCommand(mode=0))
        t0 = time.monotonic()
        rearms = 0
        for k in range(args.changes):
            if not node.supervisor.armed:  # a trip disarmed it: count it, re-arm, go on
                rearms += 1
                spin(0.05, MotorCommand(mode=0))
            value = 3.0 + 0.01 * (k % 300)  # every command differs from the one before
            spin(args.period, MotorCommand(mode=1, value=value, ramp_rate=20.0))
            if (k + 1) % 100 == 0:
                sup = node.supervisor
                print(
                    f'{k + 1}/{args.changes} set-points: accepted {sup.accepted}, re-sends '
                    f'{sup.resends}, no_ack {sup.trips["no_ack"]}, '
                    f'trips {sum(sup.trips.values())}',
                    flush=True,
                )
        spin(1.0, None)
        sup = node.supervisor
        rig = node.device.rig.stats  # type: ignore[union-attr]
        print(
            f'done in {time.monotonic() - t0:.0f} s: {args.changes} set-point changes at '
            f'corrupt_rate {args.corrupt_rate}: accepted {sup.accepted}, ACK re-sends '
            f'{sup.resends}, no_ack trips {sup.trips["no_ack"]}, all trips '
            f'{ {k: v for k, v in sup.trips.items() if v} }, re-arms {rearms}, '
            f'device frames corrupted '
            f'{rig.corrupted} of {rig.frames_sent}, ACKs sent {rig.acks}'
        )
        return 0 if sup.trips['no_ack'] == 0 else 1
    finally:
        node.destroy_node()
        ctl.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
