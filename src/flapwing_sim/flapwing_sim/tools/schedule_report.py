"""Shared parts of ``schedule`` and ``schedule_eval``: options, progress bars and the report.

The report of an evaluation (:class:`~flapwing_sim.core.schedule.ProgrammeEvaluation`) is
``report.json`` (the full summary), ``report.md`` (per-frequency table and the programme gain)
and ``schedule_contours.png``: the objective and the thrust coefficient over (f, GJ) from the
fixed-GJ runs, in the style of paper Figs. 18-19, with the schedule GJ*(f) and the best fixed
GJ drawn over the contours.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flapwing_sim.core.groups import GROUP_DEFINITIONS
from flapwing_sim.core.params import ModelParams, find_config, load_params, parse_override
from flapwing_sim.core.schedule import DeviceLimits
from flapwing_sim.core.schedule_eval import ProgrammeEvaluation
from flapwing_sim.errors import ParameterError

# Cap on cycles per case in these tools (numerics.max_cycles of the parameter file otherwise).
# On the bench set every case near the optimum settles within 12 cycles and every settled case
# 2-8 Hz within 22 (measured: run_batch over 7 frequencies x 21 GJ, 6e-5..9.4 N m^2); the cases
# still unsettled after 60 cycles are the chaotic soft-wing corner, which the optimum excludes
# anyway, and which otherwise costs 85 % of the run time by running to 200 cycles.
DEFAULT_MAX_CYCLES = 60


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Options both tools share: parameters, device limits, run control, output."""
    parser.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        dest='overrides',
        help='override a parameter, e.g. --set flight.forward_speed=3 (repeatable)',
    )
    parser.add_argument('--gj-min', type=float, metavar='N_M2',
                        help='device: lowest GJ [N m^2] (default: no limit)')  # fmt: skip
    parser.add_argument('--gj-max', type=float, metavar='N_M2',
                        help='device: highest GJ [N m^2] (default: no limit)')  # fmt: skip
    parser.add_argument(
        '--max-rate',
        type=float,
        default=math.inf,
        metavar='N_M2_PER_S',
        help='device: largest rate of change of GJ [N m^2/s] (default: no limit)',
    )
    parser.add_argument(
        '--frequency-rate',
        type=float,
        default=1.0,
        metavar='HZ_PER_S',
        help='fastest frequency change the schedule must follow [Hz/s]; with --max-rate it '
        'limits |dGJ/df| to max_rate/frequency_rate (default %(default)s)',
    )
    parser.add_argument(
        '--max-cycles',
        type=int,
        default=DEFAULT_MAX_CYCLES,
        metavar='N',
        help='cycles per case at most before it counts as not settled (default %(default)s; '
        '0: numerics.max_cycles of the parameters)',
    )
    parser.add_argument('--workers', type=int, default=2, metavar='N',
                        help='worker processes (default %(default)s)')  # fmt: skip
    parser.add_argument('--no-plots', action='store_true', help='do not write the figure')
    parser.add_argument('--no-progress', action='store_true', help='no progress bars')
    parser.add_argument('--json', action='store_true', help='print the result as JSON')


def base_params(
    path: str | None,
    overrides: list[str],
    max_cycles: int,
    flat: dict[str, Any] | None = None,
) -> ModelParams:
    """Parameters with overrides and the cycle cap.

    Args:
        path: Model YAML; None: ``flat`` if given, else bench_vehicle.yaml.
        overrides: ``KEY=VALUE`` strings (``--set``).
        max_cycles: Cap on ``numerics.max_cycles`` (0: keep the parameters' value).
        flat: Flat dotted parameters (e.g. those stored in a schedule.yaml).

    Raises:
        ParameterError: Invalid file, override or ``max_cycles`` (< 0).
    """
    if max_cycles < 0:
        msg = f'--max-cycles = {max_cycles} is invalid: expected >= 0 (0: the parameters)'
        raise ParameterError(msg)
    if path is None and flat:
        p = ModelParams().with_values(flat)
        if overrides:
            p = p.with_values(dict(parse_override(o) for o in overrides))
    else:
        p = load_params(path or find_config('bench_vehicle.yaml'), overrides)
    if max_cycles:
        p = p.with_values(
            {
                'numerics.max_cycles': max_cycles,
                'numerics.min_cycles': min(p.numerics.min_cycles, max_cycles),
            }
        )
    return p


def device_limits(args: argparse.Namespace) -> DeviceLimits:
    """Device limits from the options (raises ParameterError naming the option)."""
    return DeviceLimits(
        gj_min=args.gj_min,
        gj_max=args.gj_max,
        max_rate=args.max_rate,
        frequency_rate=args.frequency_rate,
    )


def check_workers(workers: int) -> None:
    """Raise ParameterError for ``--workers`` < 1."""
    if workers < 1:
        msg = f'--workers = {workers} is invalid: expected >= 1'
        raise ParameterError(msg)


class Bars:
    """tqdm progress bars keyed by stage (none when disabled)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._bars: dict[str, Any] = {}

    def cases(self, desc: str) -> Callable[[int, int], None] | None:
        """Callback ``(done, total)`` updating a bar of cases named ``desc``."""
        if not self.enabled:
            return None

        def update(done: int, total: int) -> None:
            self._update(desc, done, total, 'case')

        return update

    def stages(self) -> Callable[[str, int, int], None] | None:
        """Callback ``(stage, done, total)`` for :func:`compute_schedule`."""
        if not self.enabled:
            return None

        def update(stage: str, done: int, total: int) -> None:
            self._update(f'schedule {stage}', done, total, 'step')

        return update

    def _update(self, desc: str, done: int, total: int, unit: str) -> None:
        from tqdm import tqdm

        bar = self._bars.get(desc)
        if bar is None:
            bar = self._bars[desc] = tqdm(total=total, desc=desc, unit=unit, leave=True)
        bar.update(max(0, done - bar.n))

    def close(self) -> None:
        """Close every bar."""
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()


def _cell(v: float | None, spec: str = '.4g') -> str:
    return '-' if v is None or not math.isfinite(v) else format(v, spec)


def report_markdown(summary: dict[str, Any]) -> str:
    """``report.md``: per-frequency schedule vs best fixed GJ, programme means and the gain."""
    obj = summary['objective']
    prog = summary['programme']
    best_gj = summary.get('best_fixed_stiffness')
    lines = [
        '# Stiffness schedule vs the best fixed wing',
        '',
        (
            f'Objective: **{obj}** ({GROUP_DEFINITIONS[obj]}). Forward speed U = '
            f'{summary["forward_speed"]:g} m/s. Programme: {len(summary["frequencies_hz"])} '
            f'frequencies {summary["frequencies_hz"][0]:g}-{summary["frequencies_hz"][-1]:g} Hz, '
            'each weighted equally (same dwell time). Fixed-GJ grid: '
            f'{len(summary["fixed_stiffness_grid"])} values '
            f'{summary["fixed_stiffness_grid"][0]:.3g}-{summary["fixed_stiffness_grid"][-1]:.3g} '
            'N m^2 (log-spaced).'
        ),
        '',
    ]
    if best_gj is None:
        lines += [('No fixed GJ of the grid settled at every frequency: no best fixed wing, '
                  'gain not identified.'), '']  # fmt: skip
    else:
        gain = prog.get('gain_percent')
        lines += [
            f'Best fixed GJ over the whole programme: **{best_gj:.4g} N m^2**.',
            '',
            (
                f'**Gain of the schedule over the best fixed wing ({obj}, programme): '
                f'{_cell(gain, "+.2f")} %** '
                f'(thrust {_cell(prog.get("gain_thrust_percent"), "+.2f")} %, '
                f'power {_cell(prog.get("gain_power_percent"), "+.2f")} %).'
            ),
            '',
            '| | mean thrust [N] | mean power [W] | eta_P [-] | mean C_F [-] |',
            '|---|---|---|---|---|',
        ]
        for name in ('schedule', 'best_fixed'):
            p = prog[name]
            lines.append(
                f'| {name.replace("_", " ")} | {_cell(p["mean_thrust"])} | '
                f'{_cell(p["mean_power"])} | {_cell(p["propulsive_efficiency"])} | '
                f'{_cell(p["thrust_coefficient"])} |'
            )
        lines.append('')
    lines += [
        (
            '| f [Hz] | GJ sched [N m^2] | thrust [N] | power [W] | eta_P | thrust fixed [N] | '
            'power fixed [W] | eta_P fixed | gain % |'
        ),
        '|---|---|---|---|---|---|---|---|---|',
    ]
    for row in summary['per_frequency']:
        s = row['schedule']
        b = row.get('best_fixed') or {}
        flag = '' if s['settled'] else ' (not settled)'
        lines.append(
            f'| {row["frequency_hz"]:.2f} | {s["torsional_stiffness"]:.4g}{flag} | '
            f'{_cell(s["mean_thrust"])} | {_cell(s["mean_power"])} | '
            f'{_cell(s["propulsive_efficiency"])} | {_cell(b.get("mean_thrust"))} | '
            f'{_cell(b.get("mean_power"))} | {_cell(b.get("propulsive_efficiency"))} | '
            f'{_cell(row.get("gain_percent"), "+.2f")} |'
        )
    lines += [
        '',
        (
            'Every number is a model run to settled state (last cycle; vehicle totals, SI). '
            'Programme eta_P = mean thrust x U / mean power over the programme; gain = '
            '100 (schedule - fixed) / |fixed|. A case that did not settle makes its programme '
            'means undefined (-).'
        ),
        '',
    ]
    return '\n'.join(lines)


def write_report(
    evaluation: ProgrammeEvaluation, out: Path, *, plots: bool = True
) -> tuple[dict[str, Any], dict[str, str]]:
    """Write report.json, report.md and (with ``plots``) the figure; return (summary, files)."""
    out.mkdir(parents=True, exist_ok=True)
    summary = evaluation.summary()
    summary['definitions'] = dict(GROUP_DEFINITIONS)
    files = {'report_json': str(out / 'report.json'), 'report_md': str(out / 'report.md')}
    if plots:
        files['figure'] = str(write_figure(evaluation, out / 'schedule_contours.png'))
    summary['files'] = files
    Path(files['report_json']).write_text(json.dumps(summary, indent=2) + '\n', encoding='utf-8')
    Path(files['report_md']).write_text(report_markdown(summary), encoding='utf-8')
    return summary, files


def write_figure(evaluation: ProgrammeEvaluation, path: Path) -> Path:
    """Contours of the objective and of C_F over (f, GJ) with the schedule and best fixed GJ."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    design = evaluation.design
    f, g = design.frequency, design.stiffness
    settled = design.grid('settled').astype(bool)
    sched_f = np.linspace(f.min(), f.max(), 200)
    sched_g = evaluation.schedule.lookup(sched_f)
    fig, axes = plt.subplots(1, 2, figsize=(13.0, 5.2))
    panels = (
        ('propulsive_efficiency', 'propulsive efficiency eta_P [-]', 'Fig. 19'),
        ('thrust_coefficient', 'thrust coefficient C_F [-]', 'Fig. 18'),
    )
    for ax, (column, label, paper) in zip(axes, panels, strict=True):
        values = design.grid(column).astype(float)
        shown = np.where(settled & np.isfinite(values) & (values > 0.0), values, np.nan)
        if np.isfinite(shown).any() and f.size > 1:
            levels = np.linspace(0.0, float(np.nanmax(shown)), 13)
            cs = ax.contourf(f, g, shown.T, levels=levels, cmap='viridis')
            ax.contour(f, g, shown.T, levels=levels, colors='k', linewidths=0.3)
            fig.colorbar(cs, ax=ax, label=label)
        ff, gg = np.meshgrid(f, g, indexing='ij')
        ax.plot(ff[~settled], gg[~settled], 'x', color='r', ms=3, label='not settled')
        ax.plot(sched_f, sched_g, 'w-', lw=2.2, label=f'schedule GJ*(f) ({evaluation.objective})')
        ax.plot(evaluation.schedule.frequency, evaluation.schedule.torsional_stiffness, 'wo',
                ms=4, mec='k')  # fmt: skip
        if evaluation.best_index >= 0:
            best = g[evaluation.best_index]
            ax.axhline(best, color='orange', ls='--', lw=1.8, label=f'best fixed GJ {best:.3g}')
        ax.set_yscale('log')
        ax.set_xlabel('flapping frequency f [Hz]')
        ax.set_ylabel('torsional stiffness GJ [N m^2]')
        ax.set_title(f'{label.split(" [")[0]} (cf. paper {paper})')
        ax.legend(fontsize=7, loc='upper left', framealpha=0.8)
    fig.suptitle(f'Stiffness schedule over the design space, U = {evaluation.forward_speed:g} m/s')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_evaluation(summary: dict[str, Any]) -> str:
    """Terminal summary of an evaluation (a few lines)."""
    prog = summary['programme']
    obj = summary['objective']
    if summary.get('best_fixed_stiffness') is None:
        return 'evaluation: no fixed GJ settled at every frequency: gain not identified'
    s, b = prog['schedule'], prog['best_fixed']
    return (
        f'evaluation over {len(summary["frequencies_hz"])} frequencies: best fixed GJ '
        f'{summary["best_fixed_stiffness"]:.4g} N m^2\n'
        f'  schedule:   thrust {_cell(s["mean_thrust"])} N, power {_cell(s["mean_power"])} W, '
        f'eta_P {_cell(s["propulsive_efficiency"])}\n'
        f'  best fixed: thrust {_cell(b["mean_thrust"])} N, power {_cell(b["mean_power"])} W, '
        f'eta_P {_cell(b["propulsive_efficiency"])}\n'
        f'  gain of the schedule ({obj}): {_cell(prog.get("gain_percent"), "+.2f")} %'
    )
