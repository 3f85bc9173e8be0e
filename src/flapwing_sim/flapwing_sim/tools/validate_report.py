"""Files of the ``validate`` tool: report.json, report.md and the PNG figures.

Figures (matplotlib, Agg backend, in the manner of the paper's Section 7):

- ``lift.png`` / ``thrust.png`` (Figs. 16-17): bench and model over a few cycles of one step,
  the bench shifted in time by the estimated shift, as the paper shifted its 5 Hz data;
- ``mean_thrust.png`` (Fig. 8): mean thrust against frequency, bench (with the cycle-to-cycle
  scatter as error bars) and model, plus the model at the trimmed speed; sweeps only;
- ``cycle_errors.png``: per-cycle RMSE and correlation of thrust and lift over the run.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flapwing_sim.tools.validate import StepResult, Validation, ValidationOptions

__all__ = ['format_steps_table', 'render_markdown', 'write_outputs']


def _fmt(x: Any, spec: str = '.4g') -> str:
    if x is None:
        return '–'
    if isinstance(x, bool):
        return 'yes' if x else 'no'
    if isinstance(x, float | int):
        return format(x, spec) if math.isfinite(float(x)) else '–'
    return str(x)


def _pm(value: Any, err: Any, spec: str = '.4g') -> str:
    if value is None:
        return '–'
    return f'{_fmt(value, spec)} ± {_fmt(err, ".2g")}' if err is not None else _fmt(value, spec)


def render_markdown(report: dict[str, Any]) -> str:
    """The human-readable report (Markdown) from the JSON-ready report."""
    ts = report['time_shift']
    trim = report['trim']
    head = [
        f'# Validation report: `{Path(report["bag"]).name}`',
        '',
        (
            f'- Bag: `{report["bag"]}` ({report["messages"]} messages, '
            f'{_fmt(report["duration"], ".1f")} s of bench loads)'
        ),
        (
            f'- Run: **{report["kind"]}**, {len(report["steps"])} steady step(s); simulation: '
            f'**{report["simulation_source"]}** ({report["model"]["note"]})'
        ),
        (
            f'- Model: U = {_fmt(report["model"]["forward_speed"])} m/s, '
            f'GJ = {_fmt(report["model"]["torsional_stiffness"])} N m²'
        ),
        (
            '- Time shift (bench lags the model by): '
            f'**{_pm(_ms(ts["value"]), _ms(ts["stderr"]))} ms** '
            f'(spread over steps {_fmt(_ms(ts["spread"]), ".2g")} ms)'
        ),
        (
            f'- Trimmed forward speed ({trim["method"]}): '
            f'**{_pm(trim["forward_speed"], trim["forward_speed_stderr"])} m/s** '
            f'({"converged" if trim["success"] else "not reliable"}: {trim["message"]})'
        ),
        '',
        '## Steps',
        '',
        (
            '| # | f [Hz] | cycles | mean thrust bench [N] | mean thrust model [N] '
            '| thrust RMSE [N] | thrust NRMSE | thrust corr. | lift RMSE [N] | lift NRMSE '
            '| lift corr. | shift [ms] | trimmed U [m/s] | status |'
        ),
        '|---|---|---|---|---|---|---|---|---|---|---|---|---|---|',
    ]
    rows = [
        f'| {s["index"]} | {_fmt(s["frequency"], ".3g")} | {s["cycles"]} '
        f'| {_pm(s["measured_mean_thrust"], s["measured_mean_thrust_std"])} '
        f'| {_fmt(s["simulated_mean_thrust"])} | {_fmt(s["thrust_rmse"])} '
        f'| {_fmt(s["thrust_nrmse"], ".3f")} | {_fmt(s["thrust_correlation"], ".3f")} '
        f'| {_fmt(s["lift_rmse"])} | {_fmt(s["lift_nrmse"], ".3f")} '
        f'| {_fmt(s["lift_correlation"], ".3f")} '
        f'| {_pm(_ms(s["time_shift"]), _ms(s["time_shift_stderr"]), ".3g")} '
        f'| {_pm(s["trimmed_forward_speed"], s["trimmed_forward_speed_stderr"], ".3g")} '
        f'| {s["status"]} |'
        for s in report['steps']
    ]
    lines = head + rows
    summ = report['summary']
    lines += [
        '',
        (
            'Mean thrust "± x" is the cycle-to-cycle standard deviation of the bench mean; '
            "NRMSE is the RMSE over the bench signal's peak-to-peak range."
        ),
        '',
        f'## Per-cycle errors ({int(summ["cycles"] or 0)} cycles, medians)',
        '',
        '| channel | RMSE [N] | NRMSE | correlation |',
        '|---|---|---|---|',
    ]
    for ch in ('thrust', 'lift'):
        lines.append(
            f'| {ch} | {_fmt(summ[f"{ch}_rmse"])} | {_fmt(summ[f"{ch}_nrmse"], ".3f")} '
            f'| {_fmt(summ[f"{ch}_correlation"], ".3f")} |'
        )
    if report['figures']:
        lines += ['', '## Figures', '']
        titles = {
            'lift': 'Lift, bench vs model (cf. paper Fig. 16)',
            'thrust': 'Thrust, bench vs model (cf. paper Fig. 17)',
            'mean_thrust': 'Mean thrust vs frequency (cf. paper Fig. 8)',
            'cycle_errors': 'Per-cycle errors',
        }
        for key, name in report['figures'].items():
            lines += [f'### {titles.get(key, key)}', '', f'![{key}]({name})', '']
    if report['warnings']:
        lines += ['', '## Warnings', '']
        lines += [f'- {w}' for w in report['warnings']]
    lines += ['', f'Timing [s]: {report["timing"]}', '']
    return '\n'.join(lines)


def format_steps_table(report: dict[str, Any]) -> str:
    """The per-step table as plain text (what ``validate`` prints, and the demo shows).

    Columns: frequency [Hz], cycles, bench and model mean thrust [N], thrust RMSE [N], thrust
    NRMSE and correlation, time shift [ms], trimmed forward speed ± stderr [m/s].
    """
    cols = ('f [Hz]', 'cycles', 'thrust bench [N]', 'thrust model [N]', 'RMSE [N]', 'NRMSE',
            'corr', 'shift [ms]', 'trimmed U [m/s]')  # fmt: skip
    rows = [
        (
            _fmt(s['frequency'], '.3g'),
            str(s['cycles']),
            _fmt(s['measured_mean_thrust'], '.4f'),
            _fmt(s['simulated_mean_thrust'], '.4f'),
            _fmt(s['thrust_rmse'], '.4f'),
            _fmt(s['thrust_nrmse'], '.3f'),
            _fmt(s['thrust_correlation'], '.3f'),
            _fmt(_ms(s['time_shift']), '.3f'),
            _pm(s['trimmed_forward_speed'], s['trimmed_forward_speed_stderr'], '.3f'),
        )
        for s in report['steps']
    ]
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    lines = ['  '.join(c.rjust(w) for c, w in zip(cols, widths, strict=True))]
    lines += ['  '.join(v.rjust(w) for v, w in zip(r, widths, strict=True)) for r in rows]
    trim = report['trim']
    lines.append(
        f'trim ({trim["method"]}): U = '
        f'{_pm(trim["forward_speed"], trim["forward_speed_stderr"], ".4f")} m/s'
        f'{"" if trim["success"] else " (not reliable: " + str(trim["message"]) + ")"}'
    )
    return '\n'.join(lines)


def _ms(x: float | None) -> float | None:
    return None if x is None else 1e3 * x


def _overlay(val: Validation, res: StepResult, options: ValidationOptions, out: Path) -> list[str]:
    """Figs. 16-17 style overlays of one step; returns the figure keys written."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    assert res.comparison is not None
    assert res.measured is not None
    assert res.simulated is not None
    step, shift = res.step, res.comparison.time_shift
    span = min(options.plot_cycles, step.cycles) / step.frequency
    mid = 0.5 * (step.start + step.end)
    t0 = max(step.start, mid - 0.5 * span)
    t1 = t0 + span
    sim = res.simulated.between(t0, t1)
    meas = res.measured.between(t0 + shift, t1 + shift)
    written = []
    for key, label in (('lift', 'Lift $F_Z$ [N]'), ('thrust', 'Thrust $F_X$ [N]')):
        fig, ax = plt.subplots(figsize=(7.0, 3.6), dpi=110)
        ax.plot(sim.t - t0, getattr(sim, key), '-', color='k', lw=1.6, label='simulation')
        ax.plot(
            meas.t - shift - t0,
            getattr(meas, key),
            '--',
            color='tab:red',
            lw=1.1,
            label=f'bench (shifted by {-1e3 * shift:.2f} ms)',
        )
        ax.set_xlabel('time [s]')
        ax.set_ylabel(label)
        src = 'recorded simulation' if val.source == 'bag' else 'model on the recorded phase'
        ax.set_title(f'{key.capitalize()} at {step.frequency:.3g} Hz ({src})', fontsize=10)
        ax.grid(visible=True, alpha=0.3)
        ax.legend(fontsize=8, loc='best')
        fig.tight_layout()
        fig.savefig(out / f'{key}.png')
        plt.close(fig)
        written.append(key)
    return written


def _mean_thrust(val: Validation, out: Path) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    ok = [r for r in val.steps if r.comparison is not None]
    f = np.array([r.step.frequency for r in ok])
    meas = np.array([r.comparison.thrust.mean_measured for r in ok if r.comparison])
    sim = np.array([r.comparison.thrust.mean_simulated for r in ok if r.comparison])
    err = np.array([r.mean_thrust_scatter() for r in ok])
    fig, ax = plt.subplots(figsize=(6.0, 4.2), dpi=110)
    ax.errorbar(f, meas, yerr=np.nan_to_num(err), fmt='o', color='tab:red', capsize=3,
                label='bench')  # fmt: skip
    src = 'recorded simulation' if val.source == 'bag' else 'simulation'
    ax.plot(f, sim, 's', mfc='none', color='k', label=src)
    styles = iter(['-', '--', ':'])
    unsettled = False
    for label, (fg, thrust, settled) in val.curves.items():
        ax.plot(fg, thrust, next(styles, '-'), color='k', lw=1.0, label=label)
        if not np.all(settled):
            unsettled = True
            ax.plot(fg[~settled], thrust[~settled], 'x', color='tab:orange', ms=7)
    if unsettled:
        ax.plot([], [], 'x', color='tab:orange', label='model not settled (not periodic)')
    ax.set_xlabel('flapping frequency [Hz]')
    ax.set_ylabel('mean thrust [N]')
    ax.set_title('Mean thrust vs frequency', fontsize=10)
    ax.grid(visible=True, alpha=0.3)
    ax.legend(fontsize=8, loc='best')
    fig.tight_layout()
    fig.savefig(out / 'mean_thrust.png')
    plt.close(fig)


def _cycle_errors(report: dict[str, Any], out: Path) -> bool:
    cycles: Sequence[dict[str, Any]] = report['cycles']
    if not cycles:
        return False
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    def col(key: str) -> np.ndarray:
        return np.array([np.nan if c[key] is None else c[key] for c in cycles], dtype=float)

    t = col('start')
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.0, 5.0), dpi=110, sharex=True)
    a1.plot(t, col('thrust_rmse'), '.', ms=3, label='thrust')
    a1.plot(t, col('lift_rmse'), '.', ms=3, label='lift')
    a1.set_ylabel('RMSE per cycle [N]')
    a1.legend(fontsize=8)
    a1.grid(visible=True, alpha=0.3)
    a2.plot(t, col('thrust_correlation'), '.', ms=3, label='thrust')
    a2.plot(t, col('lift_correlation'), '.', ms=3, label='lift')
    a2.set_ylabel('correlation [-]')
    a2.set_xlabel('cycle start [s since the start of the bag]')
    a2.grid(visible=True, alpha=0.3)
    for s in report['steps']:
        for ax in (a1, a2):
            ax.axvline(s['start'], color='0.8', lw=0.8, zorder=0)
    fig.tight_layout()
    fig.savefig(out / 'cycle_errors.png')
    plt.close(fig)
    return True


def write_outputs(val: Validation, out: Path, options: ValidationOptions) -> dict[str, Path]:
    """Write figures, report.json and report.md into ``out`` (created if needed).

    Args:
        val: The validation (its ``report`` gets the figure names filled in).
        out: Output directory.
        options: Figure options.

    Returns:
        ``{'json': path, 'markdown': path, <figure key>: path, ...}``.

    Raises:
        OSError: The directory or a file cannot be written.
    """
    out.mkdir(parents=True, exist_ok=True)
    report = val.report
    figures: dict[str, str] = {}
    if options.figures:
        res = val.figure_step(options.figure_frequency)
        if res is not None:
            for key in _overlay(val, res, options, out):
                figures[key] = f'{key}.png'
        if val.kind == 'sweep' and sum(r.comparison is not None for r in val.steps) >= 2:
            _mean_thrust(val, out)
            figures['mean_thrust'] = 'mean_thrust.png'
        if _cycle_errors(report, out):
            figures['cycle_errors'] = 'cycle_errors.png'
    report['figures'] = figures
    paths = {'json': out / 'report.json', 'markdown': out / 'report.md'}
    paths['json'].write_text(json.dumps(report, indent=2, allow_nan=False) + '\n', 'utf-8')
    paths['markdown'].write_text(render_markdown(report), 'utf-8')
    paths.update({k: out / v for k, v in figures.items()})
    return paths
