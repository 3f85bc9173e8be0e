"""``validate`` speed: the joint identification against the first round's per-step fits.

Issue 17's target: ``validate`` on ``bags/sweep_2_8hz`` and on a 60 s, 3-topic, 640 Hz bag in
under 10 s each. Both runs happen here, in this process, one after the other on the same bag:

* baseline: the first round's pipeline (``ValidationOptions(identify=False,
  per_step_trim=True)``: a waveform trim per step plus the mean-thrust trim of a sweep), which is
  what ``validate`` ran before this issue;
* new: the default ``validate`` (joint identification of wing and bench over all steps).

Figures are off in both (the same matplotlib cost either way). Printed per bag: wall time and
process CPU time of each, and the ratio baseline / new. The 640 Hz bag is written to a temporary
directory first: bench loads = the bench set's settled cycles at 3 m/s, delayed 4 ms, with
offsets and 2 % noise, stepped 2-8 Hz (8 s dwells, 0.5 s ramps), plus rig/flap_state and
sim/wrench, all at 640 Hz.

With ``--against REV`` the default ``validate`` of the git revision ``REV`` (its
``src/flapwing_sim`` package and config exported to a temporary directory) runs on the same
bags in a child process, twice (the first run compiles that copy's kernels), and the ratio
of the second run to this tree's is printed: issue 27's time budget is "no more than 20 %
slower than before".

Run (after ``source scripts/env.sh``)::

    python benchmarks/validate_speed.py
    python benchmarks/validate_speed.py --bag bags/steady_5hz --no-synthetic
    python benchmarks/validate_speed.py --against 3711fdc --no-baseline --bag DEMO/bag
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RATE = 640.0  # [Hz] all three topics
EPOCH_NS = 1_700_000_000 * 1_000_000_000


def write_640hz_bag(path: Path) -> None:
    """60 s, rig/wrench + rig/flap_state + sim/wrench at 640 Hz (see the module docstring)."""
    from flapwing_rig.bags import BagWriter, BagWriterOptions, flapwing_typestore
    from flapwing_sim.core.params import find_config, load_params
    from flapwing_sim.core.trim import model_simulator

    prm = load_params(find_config('bench_vehicle.yaml'))
    model = model_simulator(prm)
    gj = prm.vehicle.torsional_stiffness
    steps = [(f, 8.0) for f in (2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)]
    ramp = 0.5
    knots_t: list[float] = []
    knots_f: list[float] = []
    t0 = 0.0
    for k, (f, dur) in enumerate(steps):
        knots_t += [t0, t0 + dur]
        knots_f += [f, f]
        t0 += dur + (ramp if k + 1 < len(steps) else 0.0)
    t = np.arange(0.0, t0, 1.0 / RATE)
    f_t = np.interp(t, knots_t, knots_f)
    theta = np.concatenate([[0.0], np.cumsum(np.pi * (f_t[1:] + f_t[:-1]) / RATE)])
    waves = {f: model(3.0, gj, f) for f, _ in steps}
    dwell = np.array([f for f, _ in steps])
    near = dwell[np.argmin(np.abs(f_t[:, None] - dwell[None]), axis=1)]
    delay_phase = np.interp(t - 0.004, t, theta)
    rig = np.empty((t.size, 2))
    sim = np.empty((t.size, 2))
    for f in dwell:
        sel = near == f
        rig[sel] = waves[f].evaluate(delay_phase[sel])
        sim[sel] = waves[f].evaluate(theta[sel])
    rng = np.random.default_rng(0)
    rig += np.array([0.01, -0.005]) + 0.02 * rig.std(axis=0) * rng.standard_normal(rig.shape)

    ts = flapwing_typestore()
    types = ts.types
    wrench_t, flap_t = 'geometry_msgs/msg/WrenchStamped', 'flapwing_msgs/msg/FlapState'
    header, time_t = types['std_msgs/msg/Header'], types['builtin_interfaces/msg/Time']
    vec = types['geometry_msgs/msg/Vector3']
    zero = vec(x=0.0, y=0.0, z=0.0)
    with BagWriter(path, options=BagWriterOptions(fsync=False), typestore=ts) as bag:
        for topic, kind in (('rig/wrench', wrench_t), ('rig/flap_state', flap_t),
                            ('sim/wrench', wrench_t)):  # fmt: skip
            bag.add_topic(f'/flapwing/{topic}', kind)
        for i in range(t.size):
            ns = EPOCH_NS + round(float(t[i]) * 1e9)
            h = header(stamp=time_t(sec=ns // 10**9, nanosec=ns % 10**9), frame_id='base_link')
            for topic, x in (('rig/wrench', rig[i]), ('sim/wrench', sim[i])):
                w = types['geometry_msgs/msg/Wrench'](
                    force=vec(x=float(x[0]), y=0.0, z=float(x[1])), torque=zero
                )
                msg = types[wrench_t](header=h, wrench=w)
                bag.write(f'/flapwing/{topic}', ns, bytes(ts.serialize_cdr(msg, wrench_t)))
            ph = float(theta[i] % (2 * math.pi))
            fs = types[flap_t](header=h, flap_angle=0.52 * math.sin(ph), flap_rate=0.0,
                               flap_phase=ph, frequency=float(f_t[i]), motor_voltage=6.0,
                               cycle_index=0)  # fmt: skip
            bag.write('/flapwing/rig/flap_state', ns, bytes(ts.serialize_cdr(fs, flap_t)))


def timed(bag: Path, **options: object) -> tuple[float, float, dict]:
    from flapwing_sim.core.params import find_config, load_params
    from flapwing_sim.tools.validate import ValidationOptions, validate_bag

    prm = load_params(find_config('bench_vehicle.yaml'))
    opts = ValidationOptions(figures=False, **options)  # type: ignore[arg-type]
    w0, c0 = time.perf_counter(), time.process_time()
    val = validate_bag(bag, params=prm, options=opts)
    return time.perf_counter() - w0, time.process_time() - c0, val.report


_CHILD = """
import json, sys, time
from pathlib import Path
from flapwing_sim.core.params import find_config, load_params
from flapwing_sim.tools.validate import ValidationOptions, validate_bag
prm = load_params(find_config('bench_vehicle.yaml'))
out = []
for _ in range(2):
    w0, c0 = time.perf_counter(), time.process_time()
    validate_bag(Path(sys.argv[1]), params=prm, options=ValidationOptions(figures=False))
    out.append((time.perf_counter() - w0, time.process_time() - c0))
print(json.dumps(out[-1]))
"""


def timed_at(rev: str, bag: Path, tmp: Path) -> tuple[float, float]:
    """``validate`` of revision ``rev`` on ``bag`` in a child process: (wall, CPU) [s]."""
    root = tmp / f'rev_{rev}'
    if not root.is_dir():
        root.mkdir()
        archive = subprocess.run(
            ['git', '-C', str(REPO), 'archive', rev, 'src/flapwing_sim'],
            check=True, capture_output=True,
        )  # fmt: skip
        subprocess.run(['tar', '-x', '-C', str(root)], input=archive.stdout, check=True)
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(
        [str(root / 'src' / 'flapwing_sim'), env.get('PYTHONPATH', '')]
    )
    proc = subprocess.run(
        [sys.executable, '-c', _CHILD, str(bag)], env=env, check=True, capture_output=True,
        text=True,
    )  # fmt: skip
    wall, cpu = json.loads(proc.stdout.strip().splitlines()[-1])
    return float(wall), float(cpu)


def main() -> int:
    """Run the benchmark; prints one block per bag."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument(
        '--bag',
        type=Path,
        action='append',
        default=None,
        help='bag to validate (repeatable; default bags/sweep_2_8hz)',
    )
    parser.add_argument(
        '--no-synthetic', action='store_true', help='skip the 60 s, 3-topic, 640 Hz bag'
    )
    parser.add_argument('--no-baseline', action='store_true', help='time the new pipeline only')
    parser.add_argument(
        '--against', default=None, metavar='REV',
        help="also time the default validate of git revision REV (e.g. the commit before a "
        'change) on the same bags, in a child process',
    )  # fmt: skip
    args = parser.parse_args()
    bags = args.bag or [REPO / 'bags' / 'sweep_2_8hz']
    with tempfile.TemporaryDirectory() as tmp:
        if not args.no_synthetic:
            path = Path(tmp) / 'synthetic_640hz'
            print(f'writing {path} (60 s, 3 topics, 640 Hz) ...', flush=True)
            write_640hz_bag(path)
            bags.append(path)
        for bag in bags:
            timed(bag)  # warm: kernels, model tables, imports (the child warms the same way)
            wall, cpu, rep = timed(bag)
            u = rep['identification'].get('flight.forward_speed', {})
            print(f'{bag.name}: new (joint identification): {wall:.2f} s wall, {cpu:.2f} s CPU;'
                  f' U = {u.get("value")} (identified: {u.get("identified")})')  # fmt: skip
            if not args.no_baseline:
                bwall, bcpu, _ = timed(bag, identify=False, per_step_trim=True)
                print(
                    f'{bag.name}: baseline (first-round per-step fits): {bwall:.2f} s wall, '
                    f'{bcpu:.2f} s CPU'
                )
                print(
                    f'{bag.name}: ratio baseline / new: {bwall / wall:.2f} (wall), '
                    f'{bcpu / cpu:.2f} (CPU); target: new < 10 s'
                )
            if args.against:
                rwall, rcpu = timed_at(args.against, bag, Path(tmp))
                print(
                    f'{bag.name}: validate at {args.against}: {rwall:.2f} s wall, {rcpu:.2f} s '
                    f'CPU; ratio new / {args.against}: {wall / rwall:.2f} (wall), '
                    f'{cpu / rcpu:.2f} (CPU); target: <= 1.20'
                )
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
