"""The offline ``validate`` tool on bags written here (and on any reference bag under bags/).

Synthetic bench runs: the bench loads are the model core's settled cycle at a known forward
speed (3.7 m/s), read at the flap phase delayed by a known shift, plus 5 % white noise and an
offset; the "recorded simulation" is the same model at the same speed, undelayed. The tool's own
model starts from the reference vehicle's 4 m/s, so the trims must move to 3.7 m/s (not a point
of the speed scan). Every number the report gives thus has a known true value: the shift, the
mean thrusts, the trimmed speed, the steps. (Bench and model at different speeds would differ
in phase too, so the best-matching shift would no longer be the delay.)
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.trim import CachedModel, model_simulator
from flapwing_sim.tools.validate import (
    SCHEMA,
    ValidationOptions,
    main,
    segment_steps,
    validate_bag,
)

REPO = Path(__file__).resolve().parents[3]
GJ = 0.0025  # reference GJ [N m^2], Table 1
U_CONFIGURED = 4.0  # the tool's model speed (reference_vehicle.yaml) [m/s]
U_TRUE = 3.7  # bench and recorded-simulation speed, which the trims must find [m/s]
DELAY = 0.004  # bench delay [s]
OFFSET = (0.02, -0.01)  # bench offsets of thrust, lift [N]
NOISE = 0.05  # white noise, fraction of each channel's standard deviation
RIG_RATE = 500.0  # bench sample rate [Hz] (not a multiple of the simulator's)
SIM_RATE = 320.0  # simulator sample rate [Hz] (64 samples per cycle at 5 Hz)
EPOCH_NS = 1_700_000_000 * 1_000_000_000
STEP_KEYS = {
    'frequency', 'measured_mean_thrust', 'simulated_mean_thrust', 'thrust_rmse',
    'thrust_nrmse', 'thrust_correlation', 'lift_rmse', 'lift_nrmse', 'lift_correlation',
    'time_shift', 'trimmed_forward_speed', 'trimmed_forward_speed_stderr', 'status',
}  # fmt: skip


@pytest.fixture(scope='module')
def model() -> CachedModel:
    return model_simulator(ModelParams())


def frequency_profile(
    steps: Sequence[tuple[float, float]], ramp: float, t: np.ndarray
) -> np.ndarray:
    """Frequency [Hz] at ``t``: dwells ``(f, duration)`` joined by linear ramps of ``ramp`` s."""
    knots_t, knots_f, t0 = [], [], 0.0
    for k, (f, dur) in enumerate(steps):
        knots_t += [t0, t0 + dur]
        knots_f += [f, f]
        t0 += dur + (ramp if k + 1 < len(steps) else 0.0)
    return np.interp(t, knots_t, knots_f)


def write_bag(
    path: Path,
    model: CachedModel,
    steps: Sequence[tuple[float, float]],
    *,
    ramp: float = 0.5,
    with_sim: bool = True,
    seed: int = 0,
    gap: tuple[float, float] | None = None,
) -> None:
    """A bench run as the recorder writes it (MCAP, /flapwing namespace, epoch stamps)."""
    from flapwing_rig.bags import BagWriter, BagWriterOptions, flapwing_typestore

    ts = flapwing_typestore()
    types = ts.types
    wrench_t, flap_t = 'geometry_msgs/msg/WrenchStamped', 'flapwing_msgs/msg/FlapState'
    duration = sum(d for _, d in steps) + ramp * (len(steps) - 1)
    fine = np.arange(0.0, duration, 1e-4)
    f_fine = frequency_profile(steps, ramp, fine)
    theta_fine = np.concatenate([[0.0], np.cumsum(np.pi * (f_fine[1:] + f_fine[:-1]) * 1e-4)])
    dwell = [f for f, _ in steps]

    def loads(u: float, t: np.ndarray, delay: float) -> np.ndarray:
        # Quasi-steady: the settled cycle of the nearest dwell frequency at the flap phase.
        theta = np.interp(t - delay, fine, theta_fine)
        f = np.interp(t, fine, f_fine)
        near = np.array(dwell)[np.argmin(np.abs(f[:, None] - np.array(dwell)[None]), axis=1)]
        out = np.empty((t.size, 2))
        for fd in dwell:
            sel = near == fd
            out[sel] = model(u, GJ, fd).evaluate(theta[sel])
        return out

    rng = np.random.default_rng(seed)
    t_rig = np.arange(0.0, duration, 1.0 / RIG_RATE)
    rig = loads(U_TRUE, t_rig, DELAY)
    rig += np.asarray(OFFSET) + NOISE * rig.std(axis=0) * rng.standard_normal(rig.shape)
    f_rig = frequency_profile(steps, ramp, t_rig)
    phase_rig = np.interp(t_rig, fine, theta_fine) % (2 * np.pi)
    t_sim = np.arange(0.0, duration, 1.0 / SIM_RATE)
    sim = loads(U_TRUE, t_sim, 0.0)

    header, time_t = types['std_msgs/msg/Header'], types['builtin_interfaces/msg/Time']
    vec = types['geometry_msgs/msg/Vector3']
    wrench, wrench_stamped, flap = (
        types['geometry_msgs/msg/Wrench'],
        types[wrench_t],
        types[flap_t],
    )
    zero = vec(x=0.0, y=0.0, z=0.0)

    def stamp(t: float) -> tuple[int, Any]:
        ns = EPOCH_NS + round(t * 1e9)
        return ns, header(stamp=time_t(sec=ns // 10**9, nanosec=ns % 10**9), frame_id='base_link')

    def wmsg(h: Any, x: np.ndarray) -> bytes:
        w = wrench(force=vec(x=float(x[0]), y=0.0, z=float(x[1])), torque=zero)
        return bytes(ts.serialize_cdr(wrench_stamped(header=h, wrench=w), wrench_t))

    with BagWriter(path, options=BagWriterOptions(fsync=False), typestore=ts) as bag:
        bag.add_topic('/flapwing/rig/wrench', wrench_t)
        bag.add_topic('/flapwing/rig/flap_state', flap_t)
        if with_sim:
            bag.add_topic('/flapwing/sim/wrench', wrench_t)
        for i in range(t_rig.size):
            ns, h = stamp(float(t_rig[i]))
            if gap is None or not gap[0] <= t_rig[i] < gap[1]:
                bag.write('/flapwing/rig/wrench', ns, wmsg(h, rig[i]))
            fs = flap(
                header=h, flap_angle=0.5 * math.sin(phase_rig[i]), flap_rate=0.0,
                flap_phase=float(phase_rig[i]), frequency=float(f_rig[i]), motor_voltage=6.0,
                cycle_index=0,
            )  # fmt: skip
            bag.write('/flapwing/rig/flap_state', ns, bytes(ts.serialize_cdr(fs, flap_t)))
        if with_sim:
            for i in range(t_sim.size):
                ns, h = stamp(float(t_sim[i]))
                bag.write('/flapwing/sim/wrench', ns, wmsg(h, sim[i]))


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope='module')
def steady_bag(tmp_path_factory: pytest.TempPathFactory, model: CachedModel) -> Path:
    path = tmp_path_factory.mktemp('bags') / 'steady_4hz'
    write_bag(path, model, [(4.0, 8.0)])
    return path


@pytest.fixture(scope='module')
def steady_report(
    steady_bag: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp('out') / 'steady'
    assert main([str(steady_bag), '--out', str(out), '--quiet', '--per-step-trim']) == 0
    return out, json.loads((out / 'report.json').read_text())


def test_steady_run_report(steady_report: tuple[Path, dict[str, Any]], model: CachedModel) -> None:
    out, rep = steady_report
    assert rep['schema'] == SCHEMA
    assert rep['kind'] == 'steady'
    assert rep['simulation_source'] == 'bag'
    assert rep['model']['forward_speed'] == U_CONFIGURED  # the trim's start, not the truth
    assert {'lift', 'thrust', 'cycle_errors'} <= set(rep['figures'])
    for name in ['report.md', 'report.json', *rep['figures'].values()]:
        assert (out / name).stat().st_size > 0
    (step,) = rep['steps']
    assert set(step) >= STEP_KEYS
    assert step['frequency'] == pytest.approx(4.0, abs=1e-9)
    # 8 s at 4 Hz = 32 cycles, minus 3 settling cycles and the partial cycles at the ends.
    assert 26 <= step['cycles'] <= 29
    # Shift: with 5 % noise over ~29 cycles the estimate's stderr is ~1e-5 s; allow 5 sigma
    # and at most 1 % of the bench sample period (issue 6 target).
    assert rep['time_shift']['value'] == pytest.approx(DELAY, abs=0.01 / RIG_RATE)
    assert abs(rep['time_shift']['value'] - DELAY) < 5 * rep['time_shift']['stderr']
    # Means: the model's settled means plus the offsets; the noise averages to ~1e-3 N
    # (0.05 x 1.2 N std / sqrt(14000 samples)), the fitted mean over whole cycles is exact.
    truth = model(U_TRUE, GJ, 4.0)
    assert step['measured_mean_thrust'] == pytest.approx(truth.mean_thrust + OFFSET[0], abs=3e-3)
    assert step['simulated_mean_thrust'] == pytest.approx(truth.mean_thrust, abs=1e-3)
    assert step['measured_mean_lift'] == pytest.approx(truth.mean_lift + OFFSET[1], abs=3e-3)
    assert 0.95 < step['thrust_correlation'] <= 1.0
    # Trim: issue 6 target, within 2 % at 5 % noise (and consistent with its stderr).
    trim = rep['trim']
    assert trim['method'] == 'waveform'
    assert trim['success'], trim['message']
    assert trim['forward_speed'] == pytest.approx(U_TRUE, rel=0.02)
    assert step['trimmed_forward_speed'] == trim['forward_speed']
    assert 0.0 < trim['forward_speed_stderr'] < 0.02 * U_TRUE
    assert len(rep['cycles']) == step['cycles']
    # The joint identification (one frequency: GJ stays at the prior, which is the truth here).
    ident = rep['identification']
    u = ident['flight.forward_speed']
    assert u['identified'], u['reason']
    assert u['value'] == pytest.approx(U_TRUE, rel=0.02)
    assert ident['vehicle.torsional_stiffness']['fixed']
    # One frequency: thrust offset, gain and U share the mean thrust; the lift offset is free.
    assert ident['bench.offset_z_n']['value'] == pytest.approx(OFFSET[1], abs=3e-3)
    lag = (
        ident['bench.delay_s']
        if ident['bench.delay_s']['identified']
        else ident['bench.group_delay_s']
    )
    assert lag['identified'], lag
    assert lag['value'] == pytest.approx(DELAY, abs=5e-4)
    (ist,) = ident['steps']
    assert ist['model_mean_thrust'] == pytest.approx(ist['bench_mean_thrust'], rel=0.05)
    assert ident['residual_check']['ok'], ident['residual_check']
    md = (out / 'report.md').read_text()
    assert '## Identification' in md
    assert '`flight.forward_speed`' in md
    assert '| 0 | 4 |' in md
    assert '![lift](lift.png)' in md


def test_sweep_bag_steps_and_mean_thrust_trim(
    tmp_path: Path, model: CachedModel, capsys: pytest.CaptureFixture[str]
) -> None:
    freqs = [2.0, 3.0, 4.0]
    bag = tmp_path / 'sweep'
    write_bag(bag, model, [(2.0, 5.0), (3.0, 4.0), (4.0, 4.0)], ramp=1.0)
    args = [str(bag), '--out', str(tmp_path / 'out'), '--json', '--per-step-trim']
    code, stdout, stderr = run_cli(args, capsys)
    assert code == 0, stderr
    assert '[validate' in stderr  # progress on stderr, JSON alone on stdout
    rep = json.loads(stdout)
    assert rep == json.loads((tmp_path / 'out' / 'report.json').read_text())
    assert rep['kind'] == 'sweep'
    # The steps end where the ramps start (to within a quarter of the 2 % tolerance).
    assert [s['frequency'] for s in rep['steps']] == pytest.approx(freqs, abs=1e-4)
    for s, f in zip(rep['steps'], freqs, strict=True):
        truth = model(U_TRUE, GJ, f)
        # Bench mean: model mean + offset, noise-averaged (see the steady test): 3 mN.
        assert s['measured_mean_thrust'] == pytest.approx(truth.mean_thrust + OFFSET[0], abs=3e-3)
        assert s['simulated_mean_thrust'] == pytest.approx(truth.mean_thrust, abs=1e-3)
        # Short steps at 2-3 Hz (7-8 cycles, small loads vs the noise) give a stderr of up to
        # 0.2 ms; the estimate must sit within 4 of its own standard errors.
        assert abs(s['time_shift'] - DELAY) < 4 * s['time_shift_stderr'] < 0.01 / f
        # The waveform trim has no offset term, so the 0.02 N thrust offset biases U by about
        # offset / thrust std: 1.6 % at 4 Hz, 4 % at 3 Hz, 13 % at 2 Hz (measured with and
        # without the offset: 3.82 vs 3.68 m/s at 2 Hz, 3.705 vs 3.701 at 4 Hz).
        assert s['trimmed_forward_speed'] == pytest.approx(U_TRUE, rel=0.02 if f > 2 else 0.05)
        assert s['status'] == 'ok'
    # Fig. 8 trim over the sweep: three means determine U less well than the waveform, and the
    # thrust offset biases it (3.79 m/s here, 3.706 without the offset), hence 5 %.
    assert rep['trim']['method'] == 'mean_thrust'
    assert rep['trim']['forward_speed'] == pytest.approx(U_TRUE, rel=0.05)
    assert 'mean_thrust' in rep['figures']
    assert (tmp_path / 'out' / 'mean_thrust.png').stat().st_size > 0
    # Joint identification over the three steps fits GJ too (truth: the reference 0.0025).
    ident = rep['identification']
    assert ident['flight.forward_speed']['identified'], ident['flight.forward_speed']
    assert ident['flight.forward_speed']['value'] == pytest.approx(U_TRUE, rel=0.05)
    gj = ident['vehicle.torsional_stiffness']
    assert not gj['fixed']
    if gj['identified']:
        assert gj['value'] == pytest.approx(GJ, rel=0.10)
    else:
        assert gj['reason']
    assert len(ident['steps']) == 3


def test_bag_without_simulation_runs_the_model(
    tmp_path: Path, model: CachedModel, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / 'bench_only'
    write_bag(bag, model, [(3.0, 8.0)], with_sim=False, seed=3)
    out = str(tmp_path / 'o')
    speed = f'flight.forward_speed={U_TRUE}'
    code, _, stderr = run_cli([str(bag), '--out', out, '--no-trim', '--set', speed], capsys)
    assert code == 0, stderr
    rep = json.loads((tmp_path / 'o' / 'report.json').read_text())
    assert rep['simulation_source'] == 'model'
    assert 'sim/wrench' not in rep['topics']
    (step,) = rep['steps']
    # The tool's model (reference vehicle, U set to the bench's): its settled mean. The report's
    # mean is a 6-harmonic fit of the spline through the model's 32 samples per cycle, the
    # waveform's a trapezoid sum: they differ by ~3e-6 N (measured), hence 2e-5 N.
    truth = model(U_TRUE, GJ, 3.0)
    assert step['simulated_mean_thrust'] == pytest.approx(truth.mean_thrust, abs=2e-5)
    assert rep['model']['forward_speed'] == U_TRUE
    # The model is read at the recorded flap phase, so the shift left is the bench delay.
    assert step['time_shift'] == pytest.approx(DELAY, abs=0.01 / RIG_RATE)
    assert step['trimmed_forward_speed'] is None
    assert rep['trim']['message'] == 'trim disabled (--no-trim)'
    assert rep['identification'] == {'error': 'identification disabled (--no-trim)'}


def test_a_gap_excludes_cycles_not_the_step(
    tmp_path: Path, model: CachedModel, capsys: pytest.CaptureFixture[str]
) -> None:
    """0.2 s of bench loads lost mid-step: the step is compared and identified without them."""
    bag = tmp_path / 'gapped'
    write_bag(bag, model, [(4.0, 8.0)], gap=(4.0, 4.2))
    out = tmp_path / 'o'
    code, _, stderr = run_cli([str(bag), '--out', str(out), '--no-figures', '-q'], capsys)
    assert code == 0, stderr
    rep = json.loads((out / 'report.json').read_text())
    (step,) = rep['steps']
    assert 'excluded' in step['status']
    assert step['thrust_correlation'] > 0.95
    (ist,) = rep['identification']['steps']
    assert ist['excluded_cycles'] >= 1
    assert rep['identification']['flight.forward_speed']['value'] == pytest.approx(
        U_TRUE, rel=0.02
    )


def test_overlay_without_data_in_its_window_is_skipped_not_a_crash(
    tmp_path: Path, model: CachedModel, capsys: pytest.CaptureFixture[str]
) -> None:
    """Seen on a --mcu demo bag: no bench samples where the overlay is drawn (SignalError)."""
    import dataclasses

    from flapwing_sim.tools.validate_report import _overlay

    bag = tmp_path / 'steady'
    write_bag(bag, model, [(4.0, 8.0)])
    val = validate_bag(bag, options=ValidationOptions())
    res = val.figure_step(ValidationOptions().figure_frequency)
    assert res is not None
    assert res.measured is not None
    start = res.step.start
    cut = dataclasses.replace(res, measured=res.measured.between(start - 1.0, start + 0.05))
    assert _overlay(val, cut, ValidationOptions(), tmp_path) == []
    assert 'no overlay figure' in capsys.readouterr().err
    assert set(_overlay(val, res, ValidationOptions(), tmp_path)) == {'lift', 'thrust'}


def test_segment_steps_finds_dwells_between_ramps() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 15.0, 1.0 / 200.0)
    dwells = [(2.0, 5.0), (5.0, 4.0), (8.0, 3.0)]
    f = frequency_profile(dwells, 1.5, t) * (1 + 0.003 * rng.standard_normal(t.size))
    f[::97] = 0.0  # tachometer dropouts: removed by the median filter
    steps = segment_steps(t, f, skip_cycles=3.0, min_cycles=5.0)
    assert [s.frequency for s in steps] == pytest.approx([2.0, 5.0, 8.0], abs=0.01)
    starts = [0.0, 6.5, 12.0]
    ends = [5.0, 10.5, 15.0]
    for s, t0, t1 in zip(steps, starts, ends, strict=True):
        # A step may reach into a ramp by a quarter of the 2 % tolerance (0.5 % of f / ramp
        # rate, < 0.02 s here) plus the 0.25 s median filter's blur; the skip is 3 cycles.
        assert s.start == pytest.approx(t0 + 3.0 / s.frequency, abs=0.1)
        assert s.end == pytest.approx(t1, abs=0.1)
    assert segment_steps(t, np.zeros_like(t)) == []  # motor stopped: nothing to compare


def test_command_line_errors(
    tmp_path: Path, steady_bag: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = run_cli([str(tmp_path / 'missing'), '-q'], capsys)
    assert code == 1
    assert 'cannot read bag' in err
    code, _, err = run_cli([str(steady_bag), '--set', 'flight.forward_sped=3', '-q'], capsys)
    assert code == 2
    assert 'forward_speed' in err  # the close match is suggested
    code, _, err = run_cli(
        [str(steady_bag), '--min-cycles', '1000', '-q', '--out', str(tmp_path)], capsys
    )
    assert code == 1
    assert 'no steady flapping step' in err
    with pytest.raises(ValueError, match='skip_cycles'):
        ValidationOptions(skip_cycles=-1.0)


def _bags() -> list[str]:
    """'synthetic' plus every bag under bags/ (the reference bags arrive with the demo)."""
    found = sorted(p.parent for p in (REPO / 'bags').glob('*/metadata.yaml'))
    return ['synthetic', *(str(p) for p in found)]


@pytest.mark.parametrize('bag', _bags())
def test_reference_bags_produce_report_and_figures(
    bag: str, steady_report: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    if bag == 'synthetic':  # the steady bag's report (made by the command line above)
        out, rep = steady_report
    else:
        from flapwing_sim.tools.validate_report import write_outputs

        val = validate_bag(Path(bag), options=ValidationOptions())
        out = tmp_path
        write_outputs(val, out, ValidationOptions())
        rep = json.loads((out / 'report.json').read_text())
    assert rep['schema'] == SCHEMA
    assert rep['steps']
    assert all(set(s) >= STEP_KEYS for s in rep['steps'])
    assert {'lift', 'thrust'} <= set(rep['figures'])
    if rep['kind'] == 'sweep':
        assert 'mean_thrust' in rep['figures']
    for name in ['report.json', 'report.md', *rep['figures'].values()]:
        assert (out / name).stat().st_size > 0
    ok = [s for s in rep['steps'] if s['thrust_correlation'] is not None]
    assert ok, rep['warnings']
    # A run that validates at all correlates: bench and model loads share the flap phase.
    assert max(s['lift_correlation'] for s in ok) > 0.5


NO_ROS_PROBE = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {'rclpy', 'flapwing_msgs', 'geometry_msgs', 'std_msgs',
                                  'rosidl_runtime_py', 'ament_index_python', 'flapwing_rig'}:
            raise ImportError(f'{name} is blocked: the tool must run without ROS')
sys.meta_path.insert(0, Block())
from flapwing_sim.tools.validate import main
sys.exit(main(sys.argv[1:]))
"""


def test_tool_runs_without_ros(steady_bag: Path, tmp_path: Path) -> None:
    """Only rosbags is needed: no rclpy, no generated messages, no flapwing_rig (cycle)."""
    import subprocess
    import sys

    out = tmp_path / 'noros'
    args = [str(steady_bag), '--out', str(out), '--no-trim', '--no-figures', '-q']
    proc = subprocess.run(
        [sys.executable, '-c', NO_ROS_PROBE, *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / 'report.json').read_text())['steps']
