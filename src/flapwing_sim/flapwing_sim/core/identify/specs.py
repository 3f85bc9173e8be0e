"""Keys, search bounds and required precisions of what the identification fits.

numpy/scipy/stdlib only.
"""

from __future__ import annotations

from typing import Final

from flapwing_sim.core.bench import BENCH_SPECS, BenchSpec

__all__ = [
    'CANDIDATE_WING_KEYS',
    'DEFAULT_FREE_BENCH',
    'GJ_KEY',
    'GROUP_DELAY_KEY',
    'POWER_KEYS',
    'SPECS',
    'STROKE_KEY',
    'U_KEY',
    'WING_SPECS',
    'IdentifyError',
    'valid_free_keys',
]

U_KEY: Final = 'flight.forward_speed'
GJ_KEY: Final = 'vehicle.torsional_stiffness'
GROUP_DELAY_KEY: Final = 'bench.group_delay_s'
STROKE_KEY: Final = 'kinematics.stroke_amplitude_deg'
"""Half the stroke, ``(stroke_up_deg - stroke_down_deg) / 2``, freed with the mean held."""

# Wing parameters the identification can fit: bounds of the search and required precision.
# U: the paper's Table 1 range is 2-8 m/s; the bounds are wider so that a truth near the range
# ends is not reported "at a bound". GJ: 20x below to 10x above the bench set's 0.05 N m^2.
WING_SPECS: Final[tuple[BenchSpec, ...]] = (
    BenchSpec(U_KEY, 4.0, 'm/s', 'Forward speed U of the model', 0.5, 15.0, 0.05, relative=True),
    BenchSpec(
        GJ_KEY, 0.05, 'N m^2', 'Torsional stiffness GJ of the wing', 5e-4, 0.5, 0.1, relative=True
    ),
)

# The wing keys the diagnosis frees in turn when the residual check fails (and that
# ``validate --free`` accepts). Bounds: the physically meaningful part of the model's own
# ranges (core.params); precision: what a diagnosis must resolve to name a value.
# fmt: off
CANDIDATE_WING_SPECS: Final[tuple[BenchSpec, ...]] = (
    BenchSpec('vehicle.cg_fraction', 0.5, '-',
              'Section centre of gravity aft of the leading edge, x_cg / c', 0.02, 0.98, 0.02),
    BenchSpec('vehicle.areal_density', 0.2, 'kg/m^2', 'Wing areal density rho_w',
              0.01, 2.0, 0.1, relative=True),
    BenchSpec('vehicle.ac_fraction', 0.25, '-',
              'Aerodynamic centre aft of the leading edge, x_ac / c', 0.02, 0.98, 0.02),
    BenchSpec(STROKE_KEY, 30.0, 'deg',
              'Stroke amplitude (gamma_up - gamma_down) / 2, mean angle held', 5.0, 85.0, 1.0),
    BenchSpec('aero.cl_max', 1.2, '-', 'CL_max of C_L = CL_max sin(2 alpha)',
              0.1, 6.0, 0.1, relative=True),
)
# fmt: on
CANDIDATE_WING_KEYS: Final = tuple(s.key for s in CANDIDATE_WING_SPECS)

POWER_KEYS: Final = ('bench.mechanism_efficiency', 'bench.friction_power_w')
"""Bench terms of the power fit (mean electrical power per phase; not the load fit)."""

DEFAULT_FREE_BENCH: Final[tuple[str, ...]] = (
    'bench.delay_s',
    'bench.natural_frequency_hz',
    'bench.damping_ratio',
    'bench.gain_x',
    'bench.gain_z',
    'bench.offset_x_n',
    'bench.offset_z_n',
    'bench.drift_x_n_per_s',
    'bench.drift_z_n_per_s',
    'bench.backlash_fraction',
    'bench.residual_crosstalk_xz',
    'bench.residual_crosstalk_zx',
)
"""Bench terms identified by default (efficiency and friction come from the power fit)."""

SPECS: Final = {s.key: s for s in (*WING_SPECS, *CANDIDATE_WING_SPECS, *BENCH_SPECS)}

LOAD_BENCH_KEYS: Final = tuple(
    s.key for s in BENCH_SPECS if s.key not in POWER_KEYS and s.key != 'bench.friction_onset_hz'
)
"""Bench terms of the load model (those ``free_bench`` may name)."""


def valid_free_keys() -> tuple[str, ...]:
    """Every key ``--free`` / :func:`identify`'s ``free`` accepts (wing candidates, bench)."""
    return (*CANDIDATE_WING_KEYS, *LOAD_BENCH_KEYS)


class IdentifyError(ValueError):
    """The data cannot be identified at all (no usable step, model failure at the start)."""
