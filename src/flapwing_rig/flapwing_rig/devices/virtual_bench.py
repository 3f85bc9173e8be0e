"""The virtual bench's truth (config/virtual_bench.yaml) and an in-process bench generator.

:func:`load_virtual_bench` reads the truth file: the wing (model YAML keys ``vehicle.*``,
``aero.*``, ``kinematics.*``, ``flight.*``, ``numerics.*`` applied to the model prior
``bench_vehicle.yaml``) and a ``bench:`` section. A user file needs only the keys it changes; the
others come from the shipped default. :meth:`VirtualBench.rig_config` turns it into a
:class:`~flapwing_rig.devices.virtual_rig.VirtualRigConfig` (the bench terms on the sensor,
mechanism and motor groups, against the nominal calibration of config/rig.yaml) and
:meth:`VirtualBench.load_model` tabulates the wing with the model core.

:func:`record_steps` drives a :class:`~flapwing_rig.devices.virtual_rig.VirtualRig` in this
process (no pty, no pacing: faster than real time) through steady frequency steps, decodes its
byte stream and calibrates it the way the rig node does (:mod:`flapwing_rig.signal_chain`), and
returns one :class:`flapwing_sim.core.identify.StepData` per step: the data a bench would give
the identification.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import yaml

from flapwing_rig.devices.load_model import TableLoadModel
from flapwing_rig.devices.virtual_rig import (
    SensorParams,
    VirtualRig,
    VirtualRigConfig,
)
from flapwing_rig.errors import ConfigError
from flapwing_rig.protocol import (
    GetVersion,
    Heartbeat,
    MotorCommand,
    MotorMode,
    Sample,
    Status,
    StreamDecoder,
    Tare,
    encode,
)
from flapwing_rig.signal_chain import Calibration, FlapTracker

__all__ = [
    'BENCH_KEYS',
    'DEFAULT_BENCH_FILE',
    'VirtualBench',
    'load_virtual_bench',
    'record_steps',
]

DEFAULT_BENCH_FILE: Final = Path(__file__).resolve().parents[2] / 'config' / 'virtual_bench.yaml'
WING_SECTIONS: Final = ('vehicle', 'aero', 'kinematics', 'flight', 'numerics')

BENCH_KEYS: Final[dict[str, str]] = {
    'delay_s': 's',
    'backlash_fraction': '-',
    'natural_frequency_hz': 'Hz',
    'damping_ratio': '-',
    'gain_x': '-',
    'gain_z': '-',
    'offset_x_n': 'N',
    'offset_z_n': 'N',
    'drift_x_n_per_s': 'N/s',
    'drift_z_n_per_s': 'N/s',
    'random_walk_n_per_sqrt_s': 'N/sqrt(s)',
    'noise_x_n': 'N',
    'noise_z_n': 'N',
    'crosstalk_xz': '-',
    'crosstalk_zx': '-',
    'mechanism_efficiency': '-',
    'friction_power_w': 'W',
    'friction_onset_hz': 'Hz',
}
"""Keys of the ``bench:`` section and their units."""


def _find_share_file() -> Path:
    if DEFAULT_BENCH_FILE.is_file():
        return DEFAULT_BENCH_FILE
    try:  # installed (colcon): share/flapwing_rig/config
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory('flapwing_rig')) / 'config' / 'virtual_bench.yaml'
    except Exception:
        return DEFAULT_BENCH_FILE


def _read(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        msg = f'virtual bench file {str(path)!r}: {err}'
        raise ConfigError(msg) from err
    if not isinstance(data, dict):
        msg = f'virtual bench file {str(path)!r}: expected a mapping at the top level'
        raise ConfigError(msg)
    unknown = set(data) - {*WING_SECTIONS, 'bench'}
    if unknown:
        valid = ', '.join((*WING_SECTIONS, 'bench'))
        msg = (
            f'virtual bench file {str(path)!r}: unknown section(s) {sorted(unknown)}; '
            f'valid: {valid}'
        )
        raise ConfigError(msg)
    return data


@dataclass(frozen=True)
class VirtualBench:
    """The truth of a virtual bench.

    Attributes:
        wing: Dotted model overrides applied to the prior (e.g. ``flight.forward_speed``).
        bench: The ``bench:`` values by key (all of :data:`BENCH_KEYS`).
        source: The file(s) it was read from.
    """

    wing: dict[str, object]
    bench: dict[str, float]
    source: str = ''

    def __post_init__(self) -> None:
        for key, value in self.bench.items():
            if key not in BENCH_KEYS:
                msg = f'bench.{key} is not a bench key; valid: {", ".join(BENCH_KEYS)}'
                raise ConfigError(msg)
            if isinstance(value, bool) or not isinstance(value, int | float):
                msg = f'bench.{key}={value!r} must be a number [{BENCH_KEYS[key]}]'
                raise ConfigError(msg)
        missing = set(BENCH_KEYS) - set(self.bench)
        if missing:
            msg = f'virtual bench: bench keys missing: {sorted(missing)}'
            raise ConfigError(msg)

    def truth(self) -> dict[str, float]:
        """Dotted truth values the identification reports on (wing and ``bench.*``).

        The ``bench:`` keys as written, except the terms the rig's calibration transforms
        (gains, offsets, drifts; and the residual cross-talk, which the file does not hold):
        those as the identification sees them (:meth:`calibrated_truth`).
        """
        from flapwing_sim.core.params import load_params

        params = load_params(_prior_file(), dict(self.wing))  # type: ignore[arg-type]
        out = {
            'flight.forward_speed': params.flight.forward_speed,
            'vehicle.torsional_stiffness': params.vehicle.torsional_stiffness,
        }
        out.update({f'bench.{k}': float(v) for k, v in self.bench.items()})
        out.update(self.calibrated_truth())
        return out

    def calibrated_truth(self, calibration: Calibration | None = None) -> dict[str, float]:
        """The bench terms as the identification sees them, through the rig's calibration.

        The rig reports ``F = M (g * C y + o + r t)`` with ``M`` the calibration's decoupling
        matrix (config/rig.yaml: the inverse of the nominal cross-talk), ``g`` the true over
        nominal sensitivities, ``C`` the true cross-talk and ``o``, ``r`` the offsets and drifts
        [N]. The identification's bench is ``diag(g') [[1, c_xz], [c_zx, 1]]`` with offsets
        and drifts in the calibrated frame, so its truth is ``R = M diag(g) C``: gains
        ``R_xx``, ``R_zz``, residual cross-talk ``R_xz / R_xx``, ``R_zx / R_zz``, drifts ``M r``
        and offsets 0 (the tare at rest takes ``o`` off). With the calibration matching the
        bench, ``R`` is the gains alone.

        Args:
            calibration: The calibration the data went through (default: config/rig.yaml's,
                :class:`~flapwing_rig.signal_chain.Calibration`).
        """
        b = self.bench
        cal = calibration or Calibration()
        m = np.array(cal.crosstalk_matrix, dtype=float).reshape(2, 2)
        nominal = SensorParams()
        scale = np.array(cal.load_scale_n_per_count)
        k_nom = np.array([nominal.counts_per_newton_x, nominal.counts_per_newton_z])
        g = np.array([b['gain_x'], b['gain_z']]) * k_nom * scale
        c = np.array([[1.0, b['crosstalk_xz']], [b['crosstalk_zx'], 1.0]])
        r = m @ np.diag(g) @ c
        drift = m @ (g * np.array([b['drift_x_n_per_s'], b['drift_z_n_per_s']]))
        # The rig tares at rest before it flaps (record_steps at 0.1-0.2 s, the demo before its
        # sweep): the file's offsets are taken off with the zero load, and what is left at t = 0
        # is the drift's -r t_tare, below 5e-5 N here (the identification's offset error is
        # 2e-4-5e-4 N), so 0.
        off = np.zeros(2)
        return {
            'bench.gain_x': float(r[0, 0]),
            'bench.gain_z': float(r[1, 1]),
            'bench.residual_crosstalk_xz': float(r[0, 1] / r[0, 0]),
            'bench.residual_crosstalk_zx': float(r[1, 0] / r[1, 1]),
            'bench.offset_x_n': float(off[0]),
            'bench.offset_z_n': float(off[1]),
            'bench.drift_x_n_per_s': float(drift[0]),
            'bench.drift_z_n_per_s': float(drift[1]),
        }

    def model_params(self) -> Any:
        """``flapwing_sim`` ModelParams of the emulated wing (the prior with the wing keys)."""
        from flapwing_sim.core.params import load_params

        return load_params(_prior_file(), dict(self.wing))  # type: ignore[arg-type]

    def rig_config(
        self,
        *,
        seed: int | None = 0,
        noise_scale: float = 1.0,
        base: VirtualRigConfig | None = None,
    ) -> VirtualRigConfig:
        """The virtual rig emulating this bench (other groups from ``base``)."""
        b = self.bench
        base = base or VirtualRigConfig()
        nominal = SensorParams()  # config/rig.yaml's calibration inverts these sensitivities
        kx = nominal.counts_per_newton_x * b['gain_x']
        kz = nominal.counts_per_newton_z * b['gain_z']
        try:
            sensor = dataclasses.replace(
                base.sensor,
                counts_per_newton_x=kx,
                counts_per_newton_z=kz,
                offset_x_counts=nominal.offset_x_counts + b['offset_x_n'] * kx,
                offset_z_counts=nominal.offset_z_counts + b['offset_z_n'] * kz,
                crosstalk_xz=b['crosstalk_xz'],
                crosstalk_zx=b['crosstalk_zx'],
                natural_frequency_hz=b['natural_frequency_hz'],
                damping_ratio=b['damping_ratio'],
                delay_s=b['delay_s'],
                noise_x_n=b['noise_x_n'],
                noise_z_n=b['noise_z_n'],
                drift_x_counts_per_s=b['drift_x_n_per_s'] * kx,
                drift_z_counts_per_s=b['drift_z_n_per_s'] * kz,
                random_walk_counts_per_sqrt_s=b['random_walk_n_per_sqrt_s'] * 0.5 * (kx + kz),
            )
            mechanism = dataclasses.replace(
                base.mechanism, backlash_fraction=b['backlash_fraction']
            )
            motor = dataclasses.replace(
                base.motor,
                mechanism_efficiency=b['mechanism_efficiency'],
                friction_power_w=b['friction_power_w'],
                friction_onset_hz=b['friction_onset_hz'],
            )
        except ConfigError as err:
            msg = f'virtual bench ({self.source}): {err}'
            raise ConfigError(msg) from err
        return dataclasses.replace(
            base, sensor=sensor, mechanism=mechanism, motor=motor, seed=seed,
            noise_scale=noise_scale,
        )  # fmt: skip

    def load_model(self, frequencies_hz: Sequence[float] | None = None) -> TableLoadModel:
        """The wing tabulated by the model core (settled cycles) on a frequency grid."""
        params = self.model_params()
        # As many table phases as model steps per cycle: the rig interpolates the table linearly
        # in phase, which attenuates harmonic k by about sinc^2(k / n_phase); 256 keeps it under
        # 2 % up to the 20th harmonic (a real wing is not low-passed by a table).
        # Settled far below what a run resolves (the default 1e-3 left up to 8e-5 of the
        # harmonics' size in the table: a bias the identification would carry).
        kwargs: dict[str, Any] = {
            'n_phase': max(128, int(params.numerics.steps_per_cycle)),
            'settle_tol': 1e-9,
            'max_cycles': 200,
        }
        if frequencies_hz is not None:
            kwargs['frequencies_hz'] = sorted({0.0, *(float(f) for f in frequencies_hz)})
        table = TableLoadModel.from_core(params, **kwargs)
        # ... and the rows refined by their band-limited (trigonometric) interpolant to
        # TABLE_REFINE times as many phases: linear interpolation between the model's own steps
        # low-passes harmonic k by sinc^2(k / n_phase) (0.6 % at the 10th of 256 phases), an
        # artefact of the generator that the identification would read as a softer load cell
        # (natural frequency 120.7 Hz for a true 120 with the noise off).
        return _refined(table, TABLE_REFINE)


TABLE_REFINE: Final = 4
"""Phases of the virtual bench's load table per model step (:meth:`VirtualBench.load_model`)."""


def _refined(table: TableLoadModel, factor: int) -> TableLoadModel:
    """The table with each row's trigonometric interpolant on ``factor`` x the phases."""
    n = table.n_phase
    m = n * factor

    def up(rows: np.ndarray) -> np.ndarray:
        spec = np.fft.rfft(rows, axis=1)
        if n % 2 == 0:
            spec[:, -1] *= 0.5  # the Nyquist term splits between +/- n/2 on the finer grid
        return np.asarray(np.fft.irfft(spec, m, axis=1) * (m / n))

    return TableLoadModel(
        table.frequencies_hz, up(table.thrust_n), up(table.lift_n), up(table.power_w),
        f'{table.source} (refined x{factor})',
    )  # fmt: skip


def _prior_file() -> Path:
    from flapwing_sim.core.params import find_config

    return Path(find_config('bench_vehicle.yaml'))


def load_virtual_bench(
    path: str | Path | None = None, overrides: Mapping[str, object] | None = None
) -> VirtualBench:
    """Read a virtual bench: the shipped default, updated by ``path`` and dotted ``overrides``.

    Args:
        path: A bench file (only the keys it changes are needed); None: the default alone.
        overrides: Dotted keys (``bench.delay_s``, ``flight.forward_speed``, ...) applied last.

    Raises:
        ConfigError: Unreadable file, unknown section or key, or a bad value.
    """
    default_file = _find_share_file()
    layers = [_read(default_file)]
    sources = [str(default_file)]
    if path is not None:
        p = Path(path)
        if not p.is_file():
            msg = f'virtual bench file {str(p)!r} does not exist'
            raise ConfigError(msg)
        layers.append(_read(p))
        sources.append(str(p))
    wing: dict[str, object] = {}
    bench: dict[str, float] = {}
    for layer in layers:
        for section, values in layer.items():
            if values is None:
                continue
            if not isinstance(values, dict):
                msg = f'virtual bench: section {section!r} must be a mapping'
                raise ConfigError(msg)
            for key, value in values.items():
                if section == 'bench':
                    bench[str(key)] = value
                else:
                    wing[f'{section}.{key}'] = value
    for key, value in (overrides or {}).items():
        if key.startswith('bench.'):
            bench[key.removeprefix('bench.')] = value  # type: ignore[assignment]
        else:
            wing[key] = value
    return VirtualBench(wing, bench, ' + '.join(sources))


def _sample_loads(samples: Sequence[Sample], cal: Calibration) -> tuple[np.ndarray, ...]:
    tracker = FlapTracker(cal)
    n = len(samples)
    t = np.empty(n)
    thrust = np.empty(n)
    lift = np.empty(n)
    phase = np.empty(n)
    freq = np.empty(n)
    power = np.empty(n)
    angle = np.empty(n)
    wrap = 0
    last = None
    for i, s in enumerate(samples):
        if last is not None and s.device_time_us < last:
            wrap += 1 << 32
        last = s.device_time_us
        us = s.device_time_us + wrap
        tared = bool(s.status & Status.TARED)
        thrust[i], lift[i] = cal.loads(s.load_x_counts, s.load_z_counts, device_tared=tared)
        est = tracker.update(us, s.flap_counts, s.tach_count, s.tach_period_us)
        t[i] = us * 1e-6
        phase[i] = est.phase_rad
        angle[i] = est.angle_rad
        freq[i] = est.frequency_hz
        power[i] = s.motor_voltage_mv * s.motor_current_ma * 1e-6
    return t, thrust, lift, phase, freq, power, angle


def record_steps(
    bench: VirtualBench,
    frequencies_hz: Sequence[float],
    *,
    settle_s: float = 2.5,
    step_s: float = 4.0,
    seed: int | None = 0,
    noise_scale: float = 1.0,
    load_model: TableLoadModel | None = None,
    distort: Any = None,
) -> list[Any]:
    """Run the virtual bench in-process through steady steps and return what it measured.

    The rig tares at rest, then steps through the frequencies (frequency mode, ramp 20 Hz/s);
    each step waits ``settle_s`` and records ``step_s``.

    Args:
        bench: The truth.
        frequencies_hz: Step frequencies [Hz] (> 0, <= the rig's 12 Hz limit).
        settle_s: Time allowed to settle after each change [s].
        step_s: Recorded time per step [s].
        seed: Noise seed.
        noise_scale: Multiplies every noise and drift term.
        load_model: A ready load table (else tabulated from the truth at the step frequencies).
        distort: Optional ``distort(t, thrust, lift) -> (thrust, lift)`` applied to the
            calibrated loads (to emulate an effect the bench model lacks).

    Returns:
        ``list[flapwing_sim.core.identify.StepData]``, one per step.

    Raises:
        ConfigError: A bad frequency or bench value.
    """
    from flapwing_sim.core.identify import StepData

    for f in frequencies_hz:
        if not 0.0 < f <= 12.0:
            msg = f'record_steps: frequency {f!r} Hz is outside (0, 12] Hz'
            raise ConfigError(msg)
    rig = VirtualRig(bench.rig_config(seed=seed, noise_scale=noise_scale),
                     load_model or bench.load_model(frequencies_hz))  # fmt: skip
    fs = rig.sample_rate_hz
    decoder = StreamDecoder()
    seq = 0
    chunk = max(1, round(0.02 * fs))

    def send(frame: Any) -> None:
        nonlocal seq
        seq = (seq + 1) % 65536
        rig.receive(encode(frame, seq=seq))

    def run(seconds: float) -> list[Sample]:
        out: list[Sample] = []
        for _ in range(max(1, round(seconds * fs / chunk))):
            send(Heartbeat(token=seq))
            out += [f for f in decoder.feed(rig.advance(chunk)) if isinstance(f, Sample)]
        return out

    rig.link_up()
    send(GetVersion())
    run(0.1)
    send(Tare(samples=200))
    run(0.3)
    cal = Calibration()
    steps = []
    for f in frequencies_hz:
        send(MotorCommand(MotorMode.FREQUENCY, float(f), 20.0))
        run(settle_s + abs(f) / 20.0)
        samples = run(step_s)
        t, thrust, lift, phase, freq, power, angle = _sample_loads(samples, cal)
        if distort is not None:
            thrust, lift = distort(t, thrust, lift)
        good = np.isfinite(phase)
        f_meas = float(np.median(freq[good & (freq > 0)]))
        steps.append(
            StepData(
                frequency_hz=f_meas,
                time_s=t[good],
                phase_rad=phase[good],
                thrust_n=np.asarray(thrust)[good],
                lift_n=np.asarray(lift)[good],
                power_w=power[good],
                flap_angle_rad=angle[good],
                label=f'{f:g} Hz',
            )
        )
    send(MotorCommand(MotorMode.STOP, 0.0, 1.0))
    if math.isnan(steps[0].frequency_hz):  # pragma: no cover - defensive
        msg = 'record_steps: no tachometer frequency recorded'
        raise ConfigError(msg)
    return steps
