"""``sweep``: design-space map of thrust and efficiency (paper Section 8, Figs. 18-19).

Runs a grid over two parameters -- by default the reduced frequency f_R and the stiffness
parameter k_W of the reference vehicle, each mapped back to a physical frequency and GJ --
every case to settled state, in parallel, resumably; writes a tidy table (CSV and NPZ), the
optimal-stiffness curves k_W*(f_R) for thrust and for efficiency, figures in the style of
Figs. 18-19 and a JSON summary. Runs without ROS (``ros2 run flapwing_sim sweep`` works too).

Examples::

    sweep --out out/sweep                                   # 41 x 41 f_R x k_W, all cores
    sweep --x f_R:0.5:3:21 --y k_W:0.1:30:21:log --set vehicle.areal_density=0.1
    sweep --x flight.forward_speed:2:8:13 --y kinematics.frequency:1:10:19 --out out/uf
    sweep --dask tcp://scheduler:8786 --out out/big        # on an existing Dask cluster
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flapwing_sim.core.params import load_params
from flapwing_sim.core.sweep import (
    Axis,
    OptimumCurve,
    SweepGrid,
    SweepResult,
    default_axes,
    definitions,
    optimum_curve,
    run_sweep,
    save_table_npz,
    trend_checks,
    write_table_csv,
)
from flapwing_sim.errors import ParameterError

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

_DEFAULT_X, _DEFAULT_Y = default_axes()


def _axis_text(axis: Axis) -> str:
    log = ':log' if axis.log else ''
    return f'{axis.key}:{axis.values[0]:g}:{axis.values[-1]:g}:{axis.size}{log}'


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sweep``."""
    parser = argparse.ArgumentParser(
        prog='sweep',
        description=(
            'Map thrust coefficient C_F and propulsive efficiency eta_P over two parameters '
            '(default: reduced frequency f_R x stiffness parameter k_W, paper Figs. 18-19), '
            'each case run to settled state with the batched solver; writes sweep.csv, '
            'sweep.npz, summary.json and PNG figures to --out. Axis keys: f_R, k_W or any '
            'numeric dotted parameter key. f_R maps to f = f_R U/(b Gamma), k_W to '
            'GJ = k_W m f^2 S^1.5 (S, m: both wings; b: full span; Gamma [rad]).'
        ),
    )
    parser.add_argument('--params', metavar='FILE', help='YAML parameter file (base case)')
    parser.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        dest='overrides',
        help='override a base parameter, e.g. --set flight.forward_speed=5 (repeatable)',
    )
    parser.add_argument(
        '--x',
        default=_axis_text(_DEFAULT_X),
        metavar='KEY:start:stop:n[:log]',
        help='first axis; one optimum is found per x value (default %(default)s)',
    )
    parser.add_argument(
        '--y',
        default=_axis_text(_DEFAULT_Y),
        metavar='KEY:start:stop:n[:log]',
        help='second axis, searched for the optimum (default %(default)s)',
    )
    parser.add_argument(
        '--out', default='sweep_out', metavar='DIR', help='output folder (default %(default)s)'
    )
    parser.add_argument(
        '--workers', type=int, metavar='N', help='worker processes (default: all cores)'
    )
    parser.add_argument(
        '--dask',
        metavar='ADDRESS|local',
        help='run chunks on a Dask distributed cluster at ADDRESS, or start a LocalCluster',
    )
    parser.add_argument('--chunk-size', type=int, metavar='N', help='cases per chunk')
    parser.add_argument(
        '--resume',
        action=argparse.BooleanOptionalAction,
        default=True,
        help='reuse finished chunks saved in DIR/chunks (default on)',
    )
    parser.add_argument(
        '--cycles', type=int, metavar='N', help='run N cycles per case instead of to settled'
    )
    parser.add_argument('--no-plots', action='store_true', help='do not write PNG figures')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    parser.add_argument('--json', action='store_true', help='print the summary as JSON')
    return parser


def _progress_bar(enabled: bool) -> tuple[Callable[[int, int], None] | None, Any]:
    if not enabled:
        return None, None
    from tqdm import tqdm

    bar: Any = None

    def update(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, initial=done, unit='case', desc='sweep', smoothing=0.1)
        else:
            bar.update(done - bar.n)

    def close() -> None:
        if bar is not None:
            bar.close()

    return update, close


def _gj_curve(result: SweepResult, curve: OptimumCurve) -> np.ndarray | None:
    """Physical GJ* at the optimum (y = k_W only)."""
    if result.grid.y.key != 'k_W':
        return None
    f = result.grid_values('kinematics.frequency')[:, 0]
    m = result.grid_values('wing_mass')[:, 0]
    s = result.grid_values('wing_area')[:, 0]
    return np.asarray(curve.y_opt * m * f * f * s**1.5)


def build_summary(result: SweepResult, files: dict[str, str]) -> dict[str, Any]:
    """JSON-ready summary: definitions, grid, statistics, optimum curves and trends."""
    table = result.table
    thrust = optimum_curve(result, 'thrust_coefficient')
    eff = optimum_curve(result, 'propulsive_efficiency')
    curves = {'thrust_coefficient': thrust.to_json(), 'propulsive_efficiency': eff.to_json()}
    for name, curve in (('thrust_coefficient', thrust), ('propulsive_efficiency', eff)):
        gj = _gj_curve(result, curve)
        if gj is not None:
            curves[name]['torsional_stiffness_opt'] = [
                float(v) if math.isfinite(v) else None for v in gj
            ]
    errors = int(np.count_nonzero(table['error'] != ''))
    return {
        'tool': 'flapwing_sim sweep',
        'definitions': definitions(),
        'grid': result.grid.describe(),
        'cases': result.grid.size,
        'settled': int(np.count_nonzero(table['settled'])),
        'errors': errors,
        'cycles_total': int(table['cycles_run'].sum()),
        'elapsed_s': result.elapsed,
        'backend': result.backend,
        'chunks': {
            'total': result.chunks_total,
            'run': result.chunks_run,
            'cached': result.chunks_cached,
        },
        'optimum': curves,
        'trends': [c.to_json() for c in trend_checks(result)],
        'notes': (
            'Metrics are those of the last cycle of each case (vehicle totals, SI). Optimum '
            'curves use settled cases only; y_opt is refined by a parabola through the best '
            'sample and its neighbours (in log10 y for a log axis), interior = bracketed.'
        ),
        'files': files,
    }


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable summary."""
    g = summary['grid']
    head = (
        f'sweep: {g["x"]["key"]} ({g["x"]["n"]}) x {g["y"]["key"]} ({g["y"]["n"]}) = '
        f'{summary["cases"]} cases in {summary["elapsed_s"]:.1f} s on {summary["backend"]} '
        f'(chunks: {summary["chunks"]["run"]} run, {summary["chunks"]["cached"]} cached)'
    )
    stats = (
        f'settled {summary["settled"]}/{summary["cases"]}, errors {summary["errors"]}, '
        f'{summary["cycles_total"]} cycles simulated'
    )
    lines = [head, stats]
    thrust = summary['optimum']['thrust_coefficient']
    eff = summary['optimum']['propulsive_efficiency']
    xk, yk = thrust['x_key'], thrust['y_key']
    gj_t = thrust.get('torsional_stiffness_opt')
    headers = [xk, f'{yk}*(C_F)', 'C_F*', f'{yk}*(eta)', 'eta_P*']
    if gj_t is not None:
        headers.append('GJ*(C_F) [N m^2]')
    widths = [max(len(h), 9) for h in headers]
    lines += [
        f'optimum along {yk} (refined; * = at the axis end, not bracketed):',
        ' '.join(h.rjust(w) for h, w in zip(headers, widths, strict=True)),
    ]
    n = len(thrust['x'])
    step = max(1, (n - 1) // 10) if n > 12 else 1

    def cell(v: float | None, interior: bool = True) -> str:
        text = '-' if v is None else f'{v:.4g}'
        return text if interior else text + '*'

    for i in list(range(0, n, step)) + ([n - 1] if (n - 1) % step else []):
        cells = [
            cell(thrust['x'][i]),
            cell(thrust['y_opt'][i], thrust['interior'][i]),
            cell(thrust['value_opt'][i]),
            cell(eff['y_opt'][i], eff['interior'][i]),
            cell(eff['value_opt'][i]),
        ]
        if gj_t is not None:
            cells.append(cell(gj_t[i]))
        lines.append(' '.join(c.rjust(w) for c, w in zip(cells, widths, strict=True)))
    lines.append('trends (Spearman rank correlation; paper = what Section 8 reports):')
    for t in summary['trends']:
        stat = '-' if t['statistic'] is None else f'{t["statistic"]:+.2f}'
        verdict = 'agrees' if t['agrees'] else 'DIFFERS'
        lines.append(f'  {t["name"]:<26} {stat:>6} n={t["points"]:<3} {t["observed"]:<15} '
                     f'{verdict} (paper: {t["paper"]})')  # fmt: skip
    if summary['files']:
        lines.append('wrote: ' + ', '.join(summary['files'].values()))
    return '\n'.join(lines)


def write_figures(result: SweepResult, out: Path) -> dict[str, str]:
    """PNG figures: C_F curves (Fig. 18 style), eta_P and C_F contours (Fig. 19 style), optima.

    Returns:
        ``{figure name: path}``.
    """
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    grid = result.grid
    x, y = grid.x, grid.y
    cf = result.grid_values('thrust_coefficient').astype(float)
    eta = result.grid_values('propulsive_efficiency').astype(float)
    settled = result.grid_values('settled').astype(bool)
    thrust = optimum_curve(result, 'thrust_coefficient')
    eff = optimum_curve(result, 'propulsive_efficiency')
    files: dict[str, str] = {}

    # Fig. 18 style: C_F over y for several x.
    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    picks = np.unique(np.linspace(0, x.size - 1, min(x.size, 6)).round().astype(int))
    colors = plt.get_cmap('viridis')(np.linspace(0.0, 0.9, picks.size))
    for color, i in zip(colors, picks, strict=True):
        ax.plot(y.values, cf[i], '-', color=color, label=f'{x.key} = {x.values[i]:.3g}')
        bad = ~settled[i]
        if bad.any():
            ax.plot(y.values[bad], cf[i, bad], 'x', color=color, ms=5)
        if np.isfinite(thrust.y_opt[i]):
            ax.plot(thrust.y_opt[i], thrust.value_opt[i], 'o', color=color, ms=6, mfc='none')
    ax.axhline(0.0, color='0.5', lw=0.8)
    if y.log:
        ax.set_xscale('log')
    ax.set_xlabel(y.label)
    ax.set_ylabel('thrust coefficient C_F [-]')
    ax.set_title('Thrust coefficient (cf. paper Fig. 18); o = optimum, x = not settled')
    ax.legend(fontsize=8)
    ax.grid(True, which='both', alpha=0.3)
    fig.tight_layout()
    files['thrust_curves'] = str(out / 'thrust_curves.png')
    fig.savefig(files['thrust_curves'], dpi=120)
    plt.close(fig)

    # Fig. 19 style: contours over (x, y), with the optimum curves overlaid.
    for name, values, label, title in (
        ('efficiency_contours', eta, 'propulsive efficiency eta_P [-]', 'Fig. 19'),
        ('thrust_contours', cf, 'thrust coefficient C_F [-]', 'Fig. 18'),
    ):
        fig, ax = plt.subplots(figsize=(7.5, 5.5))
        shown = np.where(settled & np.isfinite(values) & (values > 0.0), values, np.nan)
        if np.isfinite(shown).any():
            top = float(np.nanmax(shown))
            levels = np.linspace(0.0, top, 13)
            cs = ax.contourf(x.values, y.values, shown.T, levels=levels, cmap='viridis')
            ax.contour(x.values, y.values, shown.T, levels=levels, colors='k', linewidths=0.3)
            fig.colorbar(cs, ax=ax, label=label)
        # Not positive: net drag, or (eta_P) undefined because the mean power is <= 0.
        drag = settled & ~(values > 0.0)
        xs, ys = np.meshgrid(x.values, y.values, indexing='ij')
        ax.plot(xs[drag], ys[drag], '.', color='0.6', ms=2, label='<= 0 or undefined')
        ax.plot(xs[~settled], ys[~settled], 'x', color='r', ms=3, label='not settled')
        for curve, style, what in ((thrust, 'w-', 'C_F'), (eff, 'w--', 'eta_P')):
            ok = np.isfinite(curve.y_opt)
            ax.plot(curve.x[ok], curve.y_opt[ok], style, lw=2, label=f'{y.key}*({x.key}), {what}')
        if y.log:
            ax.set_yscale('log')
        ax.set_xlabel(x.label)
        ax.set_ylabel(y.label)
        ax.set_title(f'{label.split(" [")[0]} (cf. paper {title}); white: optimal {y.key}')
        ax.legend(fontsize=7, loc='upper right', framealpha=0.8)
        fig.tight_layout()
        files[name] = str(out / f'{name}.png')
        fig.savefig(files[name], dpi=120)
        plt.close(fig)

    # Optimum curves, dimensionless and (for k_W) physical.
    gj_t, gj_e = _gj_curve(result, thrust), _gj_curve(result, eff)
    ncols = 2 if gj_t is not None else 1
    fig, axes = plt.subplots(1, ncols, figsize=(5.5 * ncols, 4.5), squeeze=False)
    ax = axes[0, 0]
    ax.plot(thrust.x, thrust.y_opt, 'o-', ms=3, label='max C_F')
    ax.plot(eff.x, eff.y_opt, 's--', ms=3, label='max eta_P')
    if y.log:
        ax.set_yscale('log')
    ax.set_xlabel(x.label)
    ax.set_ylabel(f'optimal {y.label}')
    ax.legend()
    ax.grid(True, which='both', alpha=0.3)
    if gj_t is not None and gj_e is not None:
        ax = axes[0, 1]
        f = result.grid_values('kinematics.frequency')[:, 0]
        ax.plot(f, gj_t, 'o-', ms=3, label='max C_F')
        ax.plot(f, gj_e, 's--', ms=3, label='max eta_P')
        ax.set_yscale('log')
        ax.set_xlabel('flapping frequency f [Hz]')
        ax.set_ylabel('optimal GJ [N m^2]')
        ax.legend()
        ax.grid(True, which='both', alpha=0.3)
    fig.suptitle('Optimal stiffness schedule')
    fig.tight_layout()
    files['optimum_stiffness'] = str(out / 'optimum_stiffness.png')
    fig.savefig(files['optimum_stiffness'], dpi=120)
    plt.close(fig)
    return files


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns 0 on success, 2 on bad arguments or parameters, 130 if interrupted."""
    args = build_parser().parse_args(argv)
    try:
        base = load_params(args.params, args.overrides)
        grid = SweepGrid(Axis.parse(args.x), Axis.parse(args.y), base)
        # Build every case once up front so a bad mapped value fails before any work.
        grid.cases()
        if args.workers is not None and args.workers < 1:
            msg = f'--workers = {args.workers} is invalid: expected >= 1'
            raise ParameterError(msg)
    except (ParameterError, OSError) as err:
        print(f'sweep: {err}', file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    update, close = _progress_bar(not args.no_progress)
    try:
        result = run_sweep(
            grid,
            workers=args.workers,
            chunk_size=args.chunk_size,
            cache_dir=out / 'chunks',
            resume=args.resume,
            dask=args.dask,
            cycles=args.cycles,
            progress=update,
        )
    except KeyboardInterrupt:
        print(f'\nsweep: interrupted; finished chunks are in {out / "chunks"}; rerun the '
              'same command to resume', file=sys.stderr)  # fmt: skip
        return 130
    except ParameterError as err:
        print(f'sweep: {err}', file=sys.stderr)
        return 2
    finally:
        if close is not None:
            close()
    files = {'csv': str(out / 'sweep.csv'), 'npz': str(out / 'sweep.npz')}
    write_table_csv(result.table, files['csv'])
    save_table_npz(result, files['npz'])
    if not args.no_plots:
        files.update(write_figures(result, out))
    files['summary'] = str(out / 'summary.json')
    summary = build_summary(result, files)
    Path(files['summary']).write_text(json.dumps(summary, indent=2) + '\n', encoding='utf-8')
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


if __name__ == '__main__':
    sys.exit(main())
