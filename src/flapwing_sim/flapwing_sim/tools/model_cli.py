"""``model``: run the aeroelastic model for one case and report the settled cycle.

Usage::

    model [--params FILE] [--set KEY=VALUE ...] [--cycles N] [--json] [--out DIR]
    ros2 run flapwing_sim model ...          # the same; no ROS install is needed

The case runs until the settle test passes (at most ``numerics.max_cycles`` cycles) or for
exactly ``--cycles`` cycles. The metrics are those of the last cycle, vehicle totals (both
wings), SI units; angles in degrees only in keys ending in ``_deg``.

* Without ``--json``: a readable summary.
* ``--json``: one JSON object on stdout (:func:`summary_dict`); undefined dimensionless groups
  (e.g. with U = 0) are ``null``, never inf or NaN.
* ``--out DIR``: also writes ``series.csv`` (the whole run, one row per time step),
  ``summary.json`` and PNG figures in the manner of the paper's Figs. 9-15
  (:func:`write_figures`).

Exit status: 0 on success (also when the run did not settle: see ``settled``), 1 when the
solver diverged or an output cannot be written, 2 on invalid arguments or parameters.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.aero import angle_of_attack, relative_wind
from flapwing_sim.core.groups import GROUP_DEFINITIONS
from flapwing_sim.core.kinematics import normal_inflow
from flapwing_sim.core.metrics import HARMONICS
from flapwing_sim.core.params import PARAM_SPECS, load_params
from flapwing_sim.core.simulation import RunResult, run
from flapwing_sim.core.solver import grid_for
from flapwing_sim.core.span import SpanGrid, lagrange_row
from flapwing_sim.errors import ParameterError, SolverError

__all__ = [
    'FIGURES',
    'SERIES_COLUMNS',
    'build_parser',
    'format_summary',
    'main',
    'series_columns',
    'station_aoa',
    'summary_dict',
    'write_figures',
    'write_series_csv',
]

FloatArray = NDArray[np.float64]
TWO_PI = 2.0 * math.pi

# Units of the summary keys (SI; '-' dimensionless). Harmonic lists carry their signal's unit.
_UNITS: dict[str, str] = {
    'mean_thrust': 'N',
    'mean_thrust_inertial': 'N',
    'mean_lift': 'N',
    'mean_power': 'W',
    'mean_input_power': 'W',
    'mean_hinge_moment': 'N m',
    'thrust_amplitude': 'N',
    'lift_amplitude': 'N',
    'power_amplitude': 'W',
    'hinge_moment_amplitude': 'N m',
    'thrust_harmonics': 'N',
    'lift_harmonics': 'N',
    'power_harmonics': 'W',
    'tip_twist_harmonics': 'rad',
    'tip_twist_max': 'rad',
    'tip_twist_min': 'rad',
    'mid_twist_max': 'rad',
    'mid_twist_min': 'rad',
    'tip_twist_amplitude': 'rad',
    'twist_phase': 'rad',
    'tip_twist_max_deg': 'deg',
    'tip_twist_min_deg': 'deg',
    'mid_twist_max_deg': 'deg',
    'mid_twist_min_deg': 'deg',
    'twist_phase_deg': 'deg',
    'thrust_coefficient': '-',
    'propulsive_efficiency': '-',
    'reduced_frequency': '-',
    'stiffness_parameter': '-',
    'frequency': 'Hz',
    'start_time': 's',
    'end_time': 's',
}

# Conventions stated with every JSON summary (core/metrics.py module docstring).
_CONVENTIONS: dict[str, str] = {
    'loads': 'vehicle totals (both wings); thrust F_X positive forward, lift F_Z positive up, '
    'power P positive when the mechanism does work on the wings',
    'cycle': 'metrics of the last cycle of the run (the first cycle that passed the settle '
    'test, or the last of --cycles N)',
    'mean': 'phase average over the cycle',
    'amplitude': '(max - min)/2 over the cycle',
    'harmonics': f'magnitudes of harmonics 0..{HARMONICS} of the flapping frequency f: |mean| '
    'for k = 0, one-sided amplitude 2|X_k| for k >= 1',
    'twist': 'twist phi positive nose-up (leading edge up); mid = y = b/4, tip = y = b/2',
    'twist_phase': 'phase of the tip-twist fundamental minus that of the flap angle, wrapped '
    'to (-180, 180] deg, positive = twist leads; +90 deg is pure aerodynamic feathering',
    'settled': 'thrust, power and tip-twist harmonics 0..6 repeat from cycle to cycle within '
    'numerics.settle_tolerance for numerics.settle_cycles cycles',
    'undefined': 'a dimensionless group whose denominator vanishes (U_ref = 0, f = 0, or '
    'mean power <= 0 for eta_P) is null and listed in undefined_groups',
}

# CSV columns of series.csv, in order: name -> description (SI units in the name).
SERIES_COLUMNS: dict[str, str] = {
    't_s': 'time t [s]',
    'phase_rad': 'unwrapped flap phase theta [rad]',
    'gamma_rad': 'flap angle gamma [rad], positive wing-up',
    'gamma_dot_rad_s': 'flap rate gamma_dot [rad/s]',
    'mid_twist_rad': 'twist at y = b/4 [rad], positive nose-up',
    'tip_twist_rad': 'twist at the tip [rad]',
    'mid_aoa_rad': 'angle of attack at y = b/4 [rad]',
    'tip_aoa_rad': 'angle of attack at the tip [rad]',
    'thrust_N': 'thrust F_X, both wings [N]',
    'thrust_inertial_N': 'inertial part of F_X, both wings [N]',
    'lift_N': 'lift F_Z, both wings [N]',
    'hinge_moment_N_m': 'hinge moment, both wings [N m]',
    'power_W': 'mechanical power into both wings [W]',
}

# Figures written by --out (file name -> paper figure it follows).
FIGURES: dict[str, str] = {
    'fig09_twist_flap.png': 'Fig. 9: twist at mid-span and tip, and flap angle',
    'fig10_aoa.png': 'Fig. 10: angle of attack at mid-span and tip',
    'fig11_twist_span.png': 'Fig. 11: spanwise twist at maximum velocity and maximum flap angle',
    'fig12_aoa_span.png': 'Fig. 12: spanwise angle of attack at the same instants',
    'fig13_lift.png': 'Fig. 13: lift of both wings',
    'fig14_thrust.png': 'Fig. 14: thrust of both wings',
    'fig15_power.png': 'Fig. 15: mechanical power into both wings',
}


def _parameter_epilog() -> str:
    lines = ['parameters (--set KEY=VALUE; YAML files use the same keys, grouped):']
    for spec in PARAM_SPECS:
        unit = '' if spec.unit == '-' else f' [{spec.unit}]'
        lines.append(f'  {spec.key}{unit} = {spec.default!r}: {spec.range_text()}')
        lines.append(f'      {spec.description}')
    lines.append('')
    lines.append('dimensionless groups (null when undefined):')
    lines.extend(f'  {name}: {text}' for name, text in GROUP_DEFINITIONS.items())
    return '\n'.join(lines)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        msg = f'expected an integer >= 1, got {text!r}'
        raise argparse.ArgumentTypeError(msg)
    return value


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``model`` (keys, units and ranges in the epilog)."""
    parser = argparse.ArgumentParser(
        prog='model',
        description=(
            'Run the aeroelastic flapping-wing model (Pourtakdoust & Aliabadi 2012, '
            'docs/model.md) for one case until settled and print the metrics of the last '
            'cycle: vehicle totals (both wings), SI units.'
        ),
        epilog=_parameter_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        '--params',
        metavar='FILE',
        help='YAML parameter file (default: the built-in reference vehicle, equal to '
        'config/reference_vehicle.yaml)',
    )
    parser.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        dest='overrides',
        help='override one parameter, e.g. --set kinematics.frequency=6 (repeatable)',
    )
    parser.add_argument(
        '--cycles',
        type=_positive_int,
        metavar='N',
        help='run exactly N cycles instead of stopping when settled',
    )
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument(
        '--out',
        metavar='DIR',
        help='write series.csv, summary.json and PNG figures (paper Figs. 9-15) to DIR',
    )
    return parser


# ------------------------------------------------------------------------------ summary
def summary_dict(result: RunResult) -> dict[str, Any]:
    """JSON-ready summary of the last cycle of a run (no NaN or inf: those become None).

    Args:
        result: A completed run.

    Returns:
        Metrics of :class:`~flapwing_sim.core.metrics.CycleMetrics` (SI, plus ``*_deg``
        views), ``settled``, ``cycles_run``, resolution, ``units``, ``definitions`` and the
        flat ``parameters``.
    """
    metrics = result.final.to_dict(nan_as_none=True)
    groups = metrics.pop('group_definitions')
    params = result.params
    summary: dict[str, Any] = {
        'model': 'flapwing_sim aeroelastic flapping-wing model (docs/model.md)',
        **metrics,
        'settled': bool(result.settled),
        'cycles_run': result.cycles_run,
        'steps_per_cycle': result.steps_per_cycle,
        'span_nodes': params.numerics.span_nodes,
        'units': {k: v for k, v in _UNITS.items() if k in metrics},
        'definitions': {**groups, **_CONVENTIONS},
        'parameters': params.to_flat(),
    }
    return summary


def _num(value: object, spec: str = '.4g', unit: str = '') -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return 'undefined'
    text = format(value, spec) if isinstance(value, float | int) else str(value)
    return f'{text} {unit}'.rstrip()


def format_summary(summary: dict[str, Any]) -> str:
    """Readable multi-line text of :func:`summary_dict` output."""
    p = summary['parameters']
    harm = summary

    def harmonics(name: str, unit: str) -> str:
        return ' '.join(f'{v:.3g}' for v in harm[name]) + f' {unit}'

    settled = 'settled' if summary['settled'] else 'NOT settled'
    undefined = summary['undefined_groups']
    case = (
        f'case: f = {p["kinematics.frequency"]:g} Hz, U = {p["flight.forward_speed"]:g} m/s, '
        f'GJ = {p["vehicle.torsional_stiffness"]:g} N m^2, stroke '
        f'{p["kinematics.stroke_down_deg"]:g}..{p["kinematics.stroke_up_deg"]:g} deg, '
        f'{p["vehicle.planform"]} planform'
    )
    run_line = (
        f'run: {summary["cycles_run"]} cycles, {settled}; reported cycle '
        f'{summary["cycle_index"]} ({summary["steps_per_cycle"]} steps/cycle, '
        f'{summary["span_nodes"]} span nodes)'
    )

    def load(label: str, name: str, unit: str) -> str:
        mean = _num(summary[f'mean_{name}'], '+.4g', unit)
        amp = _num(summary[f'{name}_amplitude'], '.4g', unit)
        return f'  mean {label:<9} {mean}   amplitude {amp}'

    def twist(label: str, where: str) -> str:
        hi = _num(summary[f'{where}_twist_max_deg'], '+.1f', 'deg')
        lo = _num(summary[f'{where}_twist_min_deg'], '+.1f', 'deg')
        return f'  {label} max {hi}, min {lo}'

    phase = _num(summary['twist_phase_deg'], '+.1f', 'deg')
    lines = [
        case,
        run_line,
        'loads (both wings, last cycle):',
        load('thrust', 'thrust', 'N'),
        load('lift', 'lift', 'N'),
        load('power', 'power', 'W'),
        'twist (positive nose-up):',
        twist('tip', 'tip'),
        twist('mid', 'mid'),
        f'  phase (tip twist vs flap angle, + = leads) {phase}',
        f'harmonics 0..{HARMONICS} of f:',
        f'  thrust {harmonics("thrust_harmonics", "N")}',
        f'  lift   {harmonics("lift_harmonics", "N")}',
        f'  power  {harmonics("power_harmonics", "W")}',
        'dimensionless groups (Table 3):',
    ]
    for name in GROUP_DEFINITIONS:
        value = summary[name]
        text = 'undefined' if name in undefined or value is None else f'{value:.4g}'
        lines.append(f'  {name:<22} {text:>10}   {GROUP_DEFINITIONS[name]}')
    return '\n'.join(lines)


# ------------------------------------------------------------------------------ series
def _interp_rows(grid: SpanGrid, points: FloatArray) -> FloatArray:
    """Rows (P, N) that interpolate nodal fields to span stations ``points`` [m].

    The polynomial interpolant of the spectral (gll) scheme, linear for ``uniform``.
    """
    if grid.scheme == 'gll':
        return np.stack([lagrange_row(grid.y, float(y)) for y in points])
    eye = np.eye(grid.nodes)
    return np.stack([[np.interp(float(y), grid.y, e) for e in eye] for y in points])


def station_aoa(result: RunResult, points: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Twist and angle of attack at arbitrary span stations over the whole run.

    The twist state is interpolated from the nodes (as the solver's mid-span output is); the
    angle of attack is then evaluated exactly from the relative wind of model.md at the
    station (atan2, so +-180 deg is handled), not interpolated as an angle.

    Args:
        result: A run with full series.
        points: Span stations y [m], shape (P,).

    Returns:
        ``(twist, aoa)`` [rad], each of shape (rows, P).
    """
    p = result.params
    grid = grid_for(p)
    rows = _interp_rows(grid, np.asarray(points, dtype=float))  # (P, N)
    phi = result.twist @ rows.T
    phi_t = result.twist_rate @ rows.T
    chord = np.interp(points, grid.y, grid.chord)  # linear taper: exact
    x_cg = p.vehicle.cg_fraction * chord
    inflow = normal_inflow(
        np.asarray(points)[None, :],
        result.flap_angle[:, None],
        result.flap_rate[:, None],
        p.flight.descent_speed,
    )
    normal, tangential = relative_wind(
        np.sin(phi), np.cos(phi), inflow, p.flight.forward_speed, x_cg[None, :] * phi_t
    )
    return phi, angle_of_attack(normal, tangential)


def series_columns(result: RunResult) -> dict[str, FloatArray]:
    """The columns of ``series.csv`` (:data:`SERIES_COLUMNS`), SI units, one row per step."""
    b4 = result.params.vehicle.half_span / 2.0
    mid_twist, mid_aoa = station_aoa(result, np.asarray([b4]))
    if result.angle_of_attack.size:
        tip_aoa = result.angle_of_attack[:, -1]
    else:
        tip_aoa = station_aoa(result, np.asarray([2.0 * b4]))[1][:, 0]
    return {
        't_s': result.time,
        'phase_rad': result.phase,
        'gamma_rad': result.flap_angle,
        'gamma_dot_rad_s': result.flap_rate,
        'mid_twist_rad': mid_twist[:, 0],
        'tip_twist_rad': result.twist[:, -1],
        'mid_aoa_rad': mid_aoa[:, 0],
        'tip_aoa_rad': tip_aoa,
        'thrust_N': result.thrust,
        'thrust_inertial_N': result.thrust_inertial,
        'lift_N': result.lift,
        'hinge_moment_N_m': result.hinge_moment,
        'power_W': result.power,
    }


def write_series_csv(result: RunResult, path: str | Path) -> None:
    """Write the time series of a run as CSV (header row of :data:`SERIES_COLUMNS` names).

    Args:
        result: A completed run.
        path: Output file.
    """
    cols = series_columns(result)
    data = np.column_stack(list(cols.values()))
    np.savetxt(path, data, delimiter=',', header=','.join(cols), comments='', fmt='%.9g')


# ------------------------------------------------------------------------------ figures
def _snapshot_rows(result: RunResult) -> dict[str, int]:
    """Rows of the last cycle nearest to the paper's snapshot instants (Figs. 11-12).

    Maximum flap velocity at theta = 0 (upstroke, gamma = gamma_0) and pi (downstroke);
    maximum flap angle at pi/2 (most up) and 3 pi/2 (most down).
    """
    rows = result.cycle_rows(-1)
    theta = result.phase[rows] % TWO_PI
    start = rows.start or 0
    targets = {
        'max velocity, upstroke': 0.0,
        'most up': math.pi / 2.0,
        'max velocity, downstroke': math.pi,
        'most down': 1.5 * math.pi,
    }
    picked = {}
    for label, target in targets.items():
        dist = np.abs((theta - target + math.pi) % TWO_PI - math.pi)
        picked[label] = start + int(np.argmin(dist))
    return picked


def write_figures(result: RunResult, out: str | Path) -> dict[str, str]:
    """Write PNG figures in the manner of the paper's Figs. 9-15 (:data:`FIGURES`).

    Time plots show the whole run (top) and the last two cycles (bottom, with the flap
    angle for phase reference); angles in degrees, loads of both wings in SI units.

    Args:
        result: A completed run with the angle of attack recorded.
        out: Output folder (must exist).

    Returns:
        File name -> path of each figure written.
    """
    import matplotlib  # lazily: the model runs without matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    out = Path(out)
    cols = series_columns(result)
    t = cols['t_s']
    deg = np.degrees
    gamma = deg(cols['gamma_rad'])
    n_last = min(2, result.cycles_run)
    tail = slice(result.cycle_rows(-n_last).start, None)
    p = result.params
    title = (
        f'f = {p.kinematics.frequency:g} Hz, U = {p.flight.forward_speed:g} m/s, '
        f'GJ = {p.vehicle.torsional_stiffness:g} N m$^2$'
    )
    written: dict[str, str] = {}

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written[name] = str(path)

    def time_figure(
        name: str, curves: list[tuple[FloatArray, str]], ylabel: str, mean: bool = False
    ) -> None:
        fig, (ax_all, ax_tail) = plt.subplots(2, 1, figsize=(7.0, 5.2))
        for ax, part in ((ax_all, slice(None)), (ax_tail, tail)):
            for values, label in curves:
                ax.plot(t[part], values[part], lw=1.0, label=label)
            ax.set_xlabel('time t [s]')
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.3)
        if mean:
            for values, label in curves:
                m = float(np.mean(values[result.cycle_rows(-1)]))
                ax_tail.axhline(m, ls='--', lw=0.8, color='k', label=f'mean {label}: {m:.3g}')
        if not any(label == 'flap angle' for _, label in curves):
            twin = ax_tail.twinx()
            twin.plot(t[tail], gamma[tail], color='0.6', lw=0.8, ls=':')
            twin.set_ylabel('flap angle $\\gamma$ [deg] (dotted)')
        ax_all.set_title(f'{title}: whole run ({result.cycles_run} cycles)', fontsize=9)
        ax_tail.set_title(f'last {n_last} cycle(s)', fontsize=9)
        ax_all.legend(fontsize=8, loc='upper right')
        ax_tail.legend(fontsize=8, loc='upper left')
        save(fig, name)

    time_figure(
        'fig09_twist_flap.png',
        [
            (gamma, 'flap angle'),
            (deg(cols['mid_twist_rad']), 'twist, mid-span'),
            (deg(cols['tip_twist_rad']), 'twist, tip'),
        ],
        'angle [deg]',
    )
    time_figure(
        'fig10_aoa.png',
        [(deg(cols['mid_aoa_rad']), 'AoA, mid-span'), (deg(cols['tip_aoa_rad']), 'AoA, tip')],
        'angle of attack $\\alpha$ [deg]',
    )
    # Spanwise snapshots (Figs. 11-12) on a fine span grid.
    y_fine = np.linspace(0.0, p.vehicle.half_span, 61)
    twist_span, aoa_span = station_aoa(result, y_fine)
    picks = _snapshot_rows(result)
    for name, field, ylabel in (
        ('fig11_twist_span.png', twist_span, 'twist $\\phi$ [deg]'),
        ('fig12_aoa_span.png', aoa_span, 'angle of attack $\\alpha$ [deg]'),
    ):
        fig, ax = plt.subplots(figsize=(6.4, 3.8))
        for label, row in picks.items():
            # round() to an int so that a flap angle of -1e-15 deg prints as +0, not -0.
            at = round(float(gamma[row]))
            ax.plot(y_fine, deg(field[row]), lw=1.2, label=f'{label} ($\\gamma$ = {at:+d} deg)')
        ax.set_xlabel('span station y [m] (root 0, tip b/2)')
        ax.set_ylabel(ylabel)
        ax.set_title(f'{title}: last cycle', fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        save(fig, name)
    time_figure('fig13_lift.png', [(cols['lift_N'], 'lift F_Z')], 'lift $F_Z$ [N]', mean=True)
    time_figure(
        'fig14_thrust.png', [(cols['thrust_N'], 'thrust F_X')], 'thrust $F_X$ [N]', mean=True
    )
    time_figure('fig15_power.png', [(cols['power_W'], 'power P')], 'power P [W]', mean=True)
    return written


# ------------------------------------------------------------------------------ main
def _write_outputs(result: RunResult, summary: dict[str, Any], out: Path) -> dict[str, str]:
    out.mkdir(parents=True, exist_ok=True)
    files = {'series.csv': str(out / 'series.csv'), 'summary.json': str(out / 'summary.json')}
    write_series_csv(result, out / 'series.csv')
    (out / 'summary.json').write_text(
        json.dumps(summary, indent=2, allow_nan=False) + '\n', encoding='utf-8'
    )
    files.update(write_figures(result, out))
    return files


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns 0 on success, 1 on solver or output failure, 2 on bad input."""
    args = build_parser().parse_args(argv)
    try:
        params = load_params(args.params, args.overrides)
    except (ParameterError, OSError) as err:
        print(f'model: {err}', file=sys.stderr)
        return 2
    try:
        result = run(params, cycles=args.cycles, with_aoa=True)
    except SolverError as err:
        print(f'model: {err}', file=sys.stderr)
        return 1
    summary = summary_dict(result)
    if not result.settled and args.cycles is None:
        print(
            f'model: warning: not settled after {result.cycles_run} cycles '
            f'(numerics.max_cycles = {params.numerics.max_cycles}); metrics are of the last '
            'cycle',
            file=sys.stderr,
        )
    if args.out:
        try:
            files = _write_outputs(result, summary, Path(args.out))
        except OSError as err:
            print(f'model: cannot write outputs to {args.out}: {err}', file=sys.stderr)
            return 1
        if not args.json:
            print(f'wrote {len(files)} files to {args.out}', file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=2, allow_nan=False))
    else:
        print(format_summary(summary))
    return 0


if __name__ == '__main__':
    sys.exit(main())
