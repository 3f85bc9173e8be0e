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
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flapwing_sim.core.identify.format import format_value
from flapwing_sim.core.signals import SignalError
from flapwing_sim.tools.validate import StepResult, Validation, ValidationOptions

__all__ = [
    'diagnosis_sentence',
    'format_identification',
    'format_steps_table',
    'render_markdown',
    'write_outputs',
]


def _fmt(x: Any, spec: str = '.4g') -> str:
    if x is None:
        return '–'
    if isinstance(x, bool):
        return 'yes' if x else 'no'
    if isinstance(x, float | int):
        return format(x, spec) if math.isfinite(float(x)) else '–'
    return str(x)


def _pm(value: Any, err: Any, spec: str = '.4g') -> str:
    """``value ± err`` with the digits the error supports (``spec`` without an error)."""
    if value is None:
        return '–'
    if isinstance(err, float | int) and math.isfinite(float(err)) and float(err) > 0:
        return format_value(float(value), float(err))
    return _fmt(value, spec)


def format_identification(report: dict[str, Any], *, markdown: bool = False) -> list[str]:
    """Lines of the identification: every fitted or fixed parameter, then the steps."""
    ident = report.get('identification') or {}
    if 'error' in ident:
        return [f'identification: not available ({ident["error"]})']
    params = {k: v for k, v in ident.items() if isinstance(v, dict) and 'identified' in v}
    bar = '|' if markdown else ''
    lines = []
    if markdown:
        lines += ['| parameter | value | stderr | unit | status |', '|---|---|---|---|---|']
    for key, p in params.items():
        if p['fixed']:
            status = 'fixed'
        elif p['identified']:
            status = 'identified'
        else:
            status = f'NOT identified: {p["reason"]}'
        if p['identified'] and p.get('stderr'):
            value, err = format_value(p['value'], p['stderr']).split(' ± ', 1)
        else:
            value = _fmt(p['value'], '.5g') if p['fixed'] else '–'
            err = '–'
        if markdown:
            lines.append(f'| `{key}` | {value} | {err} | {p["unit"]} | {status} |')
        else:
            lines.append(f'  {key:30s} {value:>13s} ± {err:<10s} {p["unit"]:<6s} {status}')
    check = ident.get('residual_check', {})
    lines.append(f'{bar}residual check: {"ok" if check.get("ok") else "FAILED"}: '
                 f'{check.get("note", "")}')  # fmt: skip
    power = ident.get('power') or {}
    if power.get('note'):
        lines.append(f'{bar}power: {power["note"]}')
    diag = ident.get('diagnosis')
    if diag:
        lines.append(f'{bar}diagnosis ({diag["criterion"]}): {diagnosis_sentence(diag)}')
    head = ('f [Hz]', 'bench thrust [N]', 'identified [N]', 'diff', 'thrust NRMSE',
            'lift NRMSE', 'excluded cycles (gap/transient)')  # fmt: skip
    rows = []
    for st in ident.get('steps', []):
        b, m = st['bench_mean_thrust'], st['model_mean_thrust']
        diff = f'{100 * (m - b) / b:+.1f} %' if abs(b) >= 0.1 else f'{m - b:+.4f} N'
        rows.append((_fmt(st['frequency_hz'], '.3g'), _fmt(b, '.4f'), _fmt(m, '.4f'), diff,
                     _fmt(st['thrust_nrmse'], '.3f'), _fmt(st['lift_nrmse'], '.3f'),
                     f"{st['excluded_cycles']}/{st.get('transient_cycles', 0)}"))  # fmt: skip
    if markdown:
        lines += ['', '| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
        lines += ['| ' + ' | '.join(r) + ' |' for r in rows]
    else:
        widths = [max(len(c), *(len(r[i]) for r in rows)) if rows else len(c)
                  for i, c in enumerate(head)]  # fmt: skip
        lines.append('  '.join(c.rjust(w) for c, w in zip(head, widths, strict=True)))
        lines += ['  '.join(x.rjust(w) for x, w in zip(r, widths, strict=True)) for r in rows]
    return lines


def diagnosis_sentence(diag: dict[str, Any]) -> str:
    """The report's ``identification.diagnosis`` as one line."""
    cands = diag.get('candidates') or {}
    chosen = diag.get('chosen')
    if chosen is None:
        tried = ', '.join(cands) or 'none'
        return f'no candidate key restores the residual check (tried {tried})'
    c = cands.get(chosen, {})
    delta = c.get('delta')
    others = [k for k in cands if k != chosen]
    value = format_value(diag.get('value'), diag.get('stderr'))
    return (
        f'freeing {chosen} explains the data: {value}'
        f' (Δ{diag["criterion"]} {_fmt(delta, ".3g")}); the others do not'
        + (f' ({", ".join(others)})' if others else '')
    )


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
            f'- Per-step fit ({trim["method"]}, not the identification): '
            f'{_pm(trim["forward_speed"], trim["forward_speed_stderr"])} m/s '
            f'({"converged" if trim["success"] else "not reliable"}: {trim["message"]})'
        ),
        '',
        '## Identification (wing and bench, jointly over all steady steps)',
        '',
        *format_identification(report, markdown=True),
        '',
        '## Steps (prior model; per-step fits labelled as such)',
        '',
        (
            '| # | f [Hz] | cycles | mean thrust bench [N] | mean thrust model [N] '
            '| thrust RMSE [N] | thrust NRMSE | thrust corr. | lift RMSE [N] | lift NRMSE '
            '| lift corr. | shift [ms] | per-step fit U [m/s] | status |'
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
            'corr', 'shift [ms]', 'per-step U [m/s]')  # fmt: skip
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
        f'per-step fit ({trim["method"]}): U = '
        f'{_pm(trim["forward_speed"], trim["forward_speed_stderr"], ".4f")} m/s'
        f'{"" if trim["success"] else " (not reliable: " + str(trim["message"]) + ")"}'
    )
    lines.append('identification (joint, all steady steps):')
    lines += format_identification(report)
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
    # Inside the compared window: cycles a gap touched are left out of it, and may hold no data.
    lo, hi = res.comparison.window_start, res.comparison.window_end
    span = min(options.plot_cycles / step.frequency, hi - lo)
    t0 = max(lo, 0.5 * (lo + hi) - 0.5 * span)
    t1 = t0 + span
    try:
        sim = res.simulated.between(t0, t1)
        meas = res.measured.between(t0 + shift, t1 + shift)
    except SignalError as err:
        print(f'validate: no overlay figure for {step.frequency:.3g} Hz: {err}', file=sys.stderr)
        return []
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
        ident = _identified_series(val, res, t0 + shift, t1 + shift)
        if ident is not None:
            ax.plot(ident[0] - shift - t0, ident[1 if key == 'thrust' else 2], '-',
                    color='tab:blue', lw=1.0, label='identified model + bench')  # fmt: skip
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


def _identified_series(
    val: Validation, res: StepResult, t0: float, t1: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(t, thrust, lift) of the identified model through the identified bench on ``[t0, t1]``."""
    ident = val.identification
    k = res.step.index
    if ident is None or k >= len(val.step_data) or val.step_data[k] is None:
        return None
    j = sum(1 for d in val.step_data[:k] if d is not None)
    data = val.step_data[k]
    assert data is not None
    sel = (data.time_s >= t0) & (data.time_s <= t1)
    if np.count_nonzero(sel) < 2:
        return None
    t = data.time_s[sel]
    thrust, lift = ident.predict(j, t, data.phase()[sel])
    return t, thrust, lift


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
    ident = val.report.get('identification', {}) if val.report else {}
    if ident.get('steps'):
        fi = [st['frequency_hz'] for st in ident['steps']]
        mi = [st['model_mean_thrust'] for st in ident['steps']]
        ax.plot(fi, mi, 'D', mfc='none', color='tab:blue', label='identified model + bench')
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
