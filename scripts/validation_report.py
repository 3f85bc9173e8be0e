#!/usr/bin/env python3
"""Compute every table and figure of docs/validation.md with the model core.

Runs the printed parameter set (``config/reference_vehicle.yaml``) and the effective bench set
(``config/bench_vehicle.yaml``) against what the paper reports, plus the stiffness trends and
the convergence study, and prints the tables as markdown (one ``## section`` each). Figures go
to ``--figures`` (default docs/figures), as small palette PNGs. Usage::

    source scripts/env.sh
    python scripts/validation_report.py                     # all sections, ~1 min on one core
    python scripts/validation_report.py --only convergence  # one section
    python scripts/validation_report.py --no-figures

Nothing here changes the model: every number comes from :func:`flapwing_sim.core.run` or
:func:`flapwing_sim.core.run_batch` with the shipped YAML files and dotted overrides.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import shutil
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'src' / 'flapwing_sim'))

from flapwing_sim.core import (
    CaseResult,
    ModelParams,
    RunResult,
    find_config,
    load_params,
    run,
    run_batch,
)
from flapwing_sim.core.aero import angle_of_attack, force_coefficients, relative_wind
from flapwing_sim.core.kinematics import harmonic_flap, normal_inflow
from flapwing_sim.core.solver import grid_for
from flapwing_sim.tools import model_cli

FloatArray = NDArray[np.float64]
REPO = Path(__file__).resolve().parents[1]
DEG = math.degrees
FREQS = tuple(float(f) for f in np.arange(0.5, 10.01, 0.5))  # [Hz]: Fig. 8 and beyond
PAPER_RATIO = 4.5  # aero:inertia, Section 6 (Figs. 9 and 11)


def _cases() -> dict[str, ModelParams]:
    return {
        'printed': load_params(find_config('reference_vehicle.yaml')),
        'bench': load_params(find_config('bench_vehicle.yaml')),
    }


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, bool):
            return 'yes' if v else 'no'
        if isinstance(v, float):
            return '–' if not math.isfinite(v) else f'{v:.4g}'
        return str(v)

    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    lines += ['| ' + ' | '.join(cell(v) for v in row) + ' |' for row in rows]
    return '\n'.join(lines)


# ------------------------------------------------------------------------------ measures
def aero_inertia(result: RunResult) -> dict[str, float]:
    """Three measures of the aerodynamic-to-inertial ratio on the last cycle.

    * ``phase``: |tan(twist phase)|, i.e. the tip-twist fundamental's component in phase with
      the flap rate (aerodynamic feathering) over the one in phase with the flap angle
      (inertia): 4.5 for the paper's 4.5:1.
    * ``snapshot``: the paper's Fig. 11 reading, |tip twist| at maximum flap velocity
      (gamma = gamma_0) over |tip twist| at maximum flap angle, both half strokes averaged.
    * ``moment``: amplitude of the span-integrated aerodynamic twisting moment,
      x_ac (1/2) rho V^2 c C_N, over that of the inertial one, m' x_cg y gamma_ddot cos(phi)
      (the two forcing terms of the torsion PDE, model.md).
    """
    p = result.params
    m = result.final
    rows = result.cycle_rows(-1)
    theta = result.phase[rows] % (2.0 * math.pi)
    tip = result.twist[rows, -1]

    def at(target: float) -> float:
        i = int(np.argmin(np.abs((theta - target + math.pi) % (2.0 * math.pi) - math.pi)))
        return float(abs(tip[i]))

    snapshot = (at(0.0) + at(math.pi)) / (at(math.pi / 2.0) + at(1.5 * math.pi))
    grid = grid_for(p)
    phi = result.twist[rows]
    phi_t = result.twist_rate[rows]
    k = p.kinematics
    flap = harmonic_flap(
        result.phase[rows], 2.0 * math.pi * k.frequency, k.amplitude, k.mean_angle
    )
    inflow = normal_inflow(
        grid.y[None, :], flap.angle[:, None], flap.rate[:, None], p.flight.descent_speed
    )
    normal, tangential = relative_wind(
        np.sin(phi), np.cos(phi), inflow, p.flight.forward_speed, grid.x_cg * phi_t
    )
    alpha = angle_of_attack(normal, tangential)
    cl, cd = force_coefficients(alpha, p.aero.cl_max, p.aero.cd_max)
    cn = cl * np.cos(alpha) + cd * np.sin(alpha)
    q = 0.5 * p.flight.air_density * (normal**2 + tangential**2)
    aero = (grid.x_ac * q * grid.chord * cn) @ grid.weights
    inertial = (
        grid.mass_per_span * grid.x_cg * grid.y * flap.acceleration[:, None] * np.cos(phi)
    ) @ grid.weights
    moment = float(np.ptp(aero) / np.ptp(inertial))
    return {'phase': abs(math.tan(m.twist_phase)), 'snapshot': snapshot, 'moment': moment}


def inflow_angle_deg(p: ModelParams) -> float:
    """Tip inflow angle of the rigid wing at mid-stroke, atan(b/2 A omega / U) [deg]."""
    k = p.kinematics
    tip_speed = p.vehicle.half_span * k.amplitude * 2.0 * math.pi * k.frequency
    return DEG(math.atan2(tip_speed, p.flight.forward_speed))


def _sweep(base: ModelParams, key: str, values: Sequence[float]) -> list[CaseResult]:
    return run_batch([base.with_values({key: v}) for v in values])


# ------------------------------------------------------------------------------ sections
def section_snapshot(cases: dict[str, ModelParams]) -> str:
    """The 5 Hz case (Figs. 9-15) for both parameter sets."""
    out = []
    rows: list[list[Any]] = []
    results = {name: run(p) for name, p in cases.items()}
    for name, r in results.items():
        m = r.final
        ratio = aero_inertia(r)
        power = r.power[r.cycle_rows(-1)]
        thrust = r.thrust[r.cycle_rows(-1)]
        rows.append(
            [
                name,
                r.params.flight.forward_speed,
                r.params.vehicle.torsional_stiffness,
                r.cycles_run,
                r.settled,
                DEG(m.tip_twist_max),
                DEG(m.mid_twist_max),
                inflow_angle_deg(r.params),
                DEG(m.twist_phase),
                ratio['phase'],
                ratio['snapshot'],
                ratio['moment'],
                m.mean_thrust,
                float(thrust.min()),
                m.mean_power,
                float(power.min()),
                m.propulsive_efficiency,
                m.thrust_coefficient,
                m.reduced_frequency,
                m.stiffness_parameter,
            ]
        )
    out.append(
        _table(
            [
                'set',
                'U [m/s]',
                'GJ [N m^2]',
                'cycles',
                'settled',
                'tip twist max [deg]',
                'mid twist max [deg]',
                'tip inflow angle [deg]',
                'twist phase [deg]',
                'aero:inertia (phase)',
                'aero:inertia (Fig. 11 snapshot)',
                'aero:inertia (moments)',
                'mean thrust [N]',
                'min thrust [N]',
                'mean power [W]',
                'min power [W]',
                'eta_P',
                'C_F',
                'f_R',
                'k_W',
            ],
            rows,
        )
    )
    out.append('')
    hrows = []
    for name, r in results.items():
        m = r.final
        for label, values, unit in (
            ('thrust', m.thrust_harmonics, 'N'),
            ('lift', m.lift_harmonics, 'N'),
            ('power', m.power_harmonics, 'W'),
            ('tip twist', tuple(DEG(v) for v in m.tip_twist_harmonics), 'deg'),
        ):
            hrows.append([name, f'{label} [{unit}]', *(f'{v:.3g}' for v in values)])
        hrows.append(
            [
                name,
                'mean inertial thrust [N]',
                f'{m.mean_thrust_inertial:.2g}',
                '',
                '',
                '',
                '',
                '',
                '',
            ]
        )
    out.append(_table(['set', 'signal', *(f'k={k}' for k in range(7))], hrows))
    return '\n'.join(out)


def section_speed(cases: dict[str, ModelParams]) -> str:
    """Mean thrust against forward speed at 5 Hz for both sets (Section 8: U attenuates)."""
    speeds = (1.0, 2.0, 2.75, 3.0, 4.0, 5.0, 6.0, 8.0)
    rows = []
    res = {name: _sweep(p, 'flight.forward_speed', speeds) for name, p in cases.items()}
    for i, u in enumerate(speeds):
        row: list[Any] = [u]
        for name in cases:
            r = res[name][i]
            row += [
                r.metrics.mean_thrust,
                DEG(r.metrics.tip_twist_max),
                r.metrics.mean_power,
                f'{r.cycles_run}{"" if r.settled else " (not settled)"}',
            ]
        rows.append(row)
    header = ['U [m/s]']
    for name in cases:
        header += [
            f'{name}: thrust [N]',
            f'{name}: tip twist [deg]',
            f'{name}: power [W]',
            f'{name}: cycles',
        ]
    return _table(header, rows)


def section_frequency(cases: dict[str, ModelParams], figures: Path | None) -> str:
    """Mean thrust, power, twist and efficiency against frequency (Fig. 8)."""
    res = {name: _sweep(p, 'kinematics.frequency', FREQS) for name, p in cases.items()}
    rows = []
    for i, f in enumerate(FREQS):
        row: list[Any] = [f]
        for name in cases:
            r = res[name][i]
            m = r.metrics
            row += [
                m.mean_thrust,
                m.mean_power,
                DEG(m.tip_twist_max),
                DEG(m.twist_phase),
                m.propulsive_efficiency,
                f'{r.cycles_run}{"" if r.settled else "*"}',
            ]
        rows.append(row)
    header = ['f [Hz]']
    for name in cases:
        header += [
            f'{name}: thrust [N]',
            f'{name}: power [W]',
            f'{name}: tip twist [deg]',
            f'{name}: phase [deg]',
            f'{name}: eta_P',
            f'{name}: cycles',
        ]
    text = [_table(header, rows), '']
    # Fig. 8 shape of the bench set: line over 2-7 Hz, dead band, saturation.
    fa = np.asarray(FREQS)
    t = np.asarray([r.metrics.mean_thrust for r in res['bench']])
    lin = (fa >= 2.0) & (fa <= 7.0)
    slope, icpt = np.polyfit(fa[lin], t[lin], 1)
    fit = slope * fa + icpt
    r2 = 1.0 - np.sum((t[lin] - fit[lin]) ** 2) / np.sum((t[lin] - t[lin].mean()) ** 2)
    band = (fa >= 2.0) & (fa <= 8.0)
    i7, i8 = int(np.flatnonzero(fa == 7.0)[0]), int(np.flatnonzero(fa == 8.0)[0])
    text.append(
        f'bench set, 2-7 Hz line: slope {slope:.4f} N/Hz, zero crossing {-icpt / slope:.2f} Hz, '
        f'R^2 {r2:.4f}; thrust rising at every 0.5 Hz step 2-8 Hz: '
        f'{bool(np.all(np.diff(t[band]) > 0))}; slope 7-8 Hz / line slope '
        f'{(t[i8] - t[i7]) / slope:.2f}; thrust at 1 Hz {t[fa == 1.0][0]:.4f} N vs line '
        f'{fit[fa == 1.0][0]:.4f} N; max cycles to settle 2-8 Hz: '
        f'{max(r.cycles_run for r, b in zip(res["bench"], band, strict=True) if b)}'
    )
    if figures is not None:
        import matplotlib

        matplotlib.use('Agg')
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.4, 3.8))
        for name, style in (('printed', 'o-'), ('bench', 's-')):
            ax.plot(
                fa,
                [r.metrics.mean_thrust for r in res[name]],
                style,
                ms=3,
                lw=1.0,
                label=f'{name} set',
            )
        ax.plot(fa[lin], fit[lin], 'k--', lw=0.8, label='bench: line fit 2-7 Hz')
        ax.axhline(0.0, color='0.5', lw=0.6)
        ax.set_xlabel('flapping frequency f [Hz]')
        ax.set_ylabel('mean thrust $\\bar F_X$ [N] (both wings)')
        ax.set_title('Mean thrust against frequency (cf. paper Fig. 8)', fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        _save(fig, figures / 'fig08_mean_thrust.png')
        plt.close(fig)
    return '\n'.join(text)


def section_trends(cases: dict[str, ModelParams], figures: Path | None) -> str:
    """Stiffness, frequency and mass trends at the bench point (Section 8, Figs. 18-19)."""
    base = cases['bench']
    gjs = tuple(float(g) for g in np.geomspace(0.0025, 2.5, 19))  # printed .. 1000x printed
    freqs = tuple(float(f) for f in np.arange(1.0, 20.01, 0.5))
    grid = run_batch(
        [
            base.with_values({'vehicle.torsional_stiffness': g, 'kinematics.frequency': f})
            for g in gjs
            for f in freqs
        ]
    )
    ng, nf = len(gjs), len(freqs)
    f_arr = np.asarray(freqs)
    g_arr = np.asarray(gjs)
    settled = np.asarray([r.settled for r in grid]).reshape(ng, nf)
    # Unsettled (chaotic) cases are left out of every optimum.
    thrust = np.where(
        settled, np.asarray([r.metrics.mean_thrust for r in grid]).reshape(ng, nf), np.nan
    )
    eta = np.asarray([r.metrics.propulsive_efficiency for r in grid]).reshape(ng, nf)
    eta = np.where(settled & (thrust > 0.0), eta, np.nan)
    k_w = np.asarray([r.metrics.stiffness_parameter for r in grid]).reshape(ng, nf)
    f_r = np.asarray([r.metrics.reduced_frequency for r in grid]).reshape(ng, nf)
    i5 = int(np.flatnonzero(f_arr == 5.0)[0])

    def nanargmax(a: FloatArray) -> int:
        return int(np.nanargmax(a)) if np.any(np.isfinite(a)) else -1

    rows = []
    for j, g in enumerate(gjs):
        bt = nanargmax(thrust[j])
        be = nanargmax(eta[j])
        positive = f_arr[thrust[j] > 0.0]
        rows.append(
            [
                g,
                g / 0.0025,
                k_w[j, i5],
                thrust[j, i5],
                eta[j, i5],
                f_arr[bt],
                f_r[j, bt],
                thrust[j, bt],
                eta[j, bt],
                f_arr[be] if be >= 0 else math.nan,
                eta[j, be] if be >= 0 else math.nan,
                f'{positive.min():g}-{positive.max():g}' if positive.size else '–',
                int((~settled[j]).sum()),
            ]
        )
    text = [
        '**per wing (GJ), over f = 1-20 Hz**',
        '',
        _table(
            [
                'GJ [N m^2]',
                'x printed',
                'k_W at 5 Hz',
                'thrust at 5 Hz [N]',
                'eta_P at 5 Hz',
                'f of max thrust [Hz]',
                'f_R there',
                'max thrust [N]',
                'eta_P there',
                'f of max eta_P [Hz]',
                'max eta_P',
                'f with thrust > 0 [Hz]',
                'unsettled f',
            ],
            rows,
        ),
        '',
    ]
    rows = []
    for f_show in (2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0, 12.0):
        i = int(np.flatnonzero(f_arr == f_show)[0])
        bt = nanargmax(thrust[:, i])
        be = nanargmax(eta[:, i])
        rows.append(
            [
                f_show,
                f_r[0, i],
                g_arr[bt],
                k_w[bt, i],
                thrust[bt, i],
                g_arr[be] if be >= 0 else math.nan,
                k_w[be, i] if be >= 0 else math.nan,
                eta[be, i] if be >= 0 else math.nan,
                int((~settled[:, i]).sum()),
            ]
        )
    text += [
        '**per frequency, over GJ = 0.0025-2.5 N m^2**',
        '',
        _table(
            [
                'f [Hz]',
                'f_R',
                'GJ of max thrust [N m^2]',
                'k_W there',
                'max thrust [N]',
                'GJ of max eta_P [N m^2]',
                'k_W there',
                'max eta_P',
                'unsettled GJ',
            ],
            rows,
        ),
        '',
    ]
    # Mass at the bench point (Section 6: for a given flexibility more mass lowers thrust).
    dens = (0.1, 0.15, 0.2, 0.3, 0.4)
    mass = _sweep(base, 'vehicle.areal_density', dens)
    text.append(
        _table(
            [
                'areal density [kg/m^2]',
                'wing mass [g]',
                'mean thrust [N]',
                'tip twist [deg]',
                'twist phase [deg]',
            ],
            [
                [
                    d,
                    1000 * r.params.vehicle.wing_mass,
                    r.metrics.mean_thrust,
                    DEG(r.metrics.tip_twist_max),
                    DEG(r.metrics.twist_phase),
                ]
                for d, r in zip(dens, mass, strict=True)
            ],
        )
    )
    if figures is not None:
        import matplotlib

        matplotlib.use('Agg')
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 3, figsize=(10.5, 3.6))
        for f_show in (3.0, 5.0, 7.0, 10.0):
            i = int(np.flatnonzero(f_arr == f_show)[0])
            axes[0].semilogx(gjs, thrust[:, i], 'o-', ms=3, lw=1.0, label=f'f = {f_show:g} Hz')
        axes[0].set_xlabel('torsional stiffness GJ [N m$^2$]')
        axes[0].set_ylabel('mean thrust [N]')
        axes[0].set_title('thrust vs stiffness', fontsize=9)
        axes[0].set_ylim(-1.0, None)
        for j in (2, 5, 8, 11, 14, 18):
            lab = f'GJ = {gjs[j]:.3g}'
            axes[1].plot(f_arr, thrust[j], lw=1.0, label=lab)
            axes[2].plot(f_arr, eta[j], lw=1.0, label=lab)
        axes[1].set_xlabel('flapping frequency f [Hz]')
        axes[1].set_ylabel('mean thrust [N]')
        axes[1].set_title('thrust vs frequency (cf. Fig. 18)', fontsize=9)
        axes[1].set_ylim(-1.0, None)
        axes[2].set_xlabel('flapping frequency f [Hz]')
        axes[2].set_ylabel('propulsive efficiency $\\eta_P$ [-]')
        axes[2].set_title('efficiency vs frequency (cf. Fig. 19)', fontsize=9)
        for ax in axes:
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
        _save(fig, figures / 'trends_stiffness.png')
        plt.close(fig)
    return '\n'.join(text)


def _order(values: Sequence[float]) -> list[float]:
    """Observed order log2(|q_h - q_h/2| / |q_h/2 - q_h/4|) for each refinement triple."""
    out = [math.nan, math.nan]
    for i in range(2, len(values)):
        a = abs(values[i - 2] - values[i - 1])
        b = abs(values[i - 1] - values[i])
        out.append(math.log2(a / b) if a > 0 and b > 0 else math.nan)
    return out


def section_convergence(cases: dict[str, ModelParams]) -> str:
    """Span nodes and steps per cycle doubled, at 5 Hz (tight settle test)."""
    text = []
    tight = {'numerics.settle_tolerance': 1e-9, 'numerics.max_cycles': 400}
    studies: list[tuple[str, str, list[tuple[int, int]], str]] = [
        ('bench', 'gll', [(9, 32), (17, 64), (33, 128), (65, 256), (129, 512)], 'both'),
        ('bench', 'uniform', [(9, 32), (17, 64), (33, 128), (65, 256), (129, 512)], 'both'),
        ('bench', 'gll', [(33, s) for s in (32, 64, 128, 256, 512)], 'time'),
        ('bench', 'gll', [(n, 1024) for n in (5, 9, 17, 33)], 'space'),
        ('printed', 'gll', [(9, 32), (17, 64), (33, 128), (65, 256), (129, 512)], 'both'),
    ]
    for name, scheme, levels, kind in studies:
        params = [
            cases[name].with_values(
                {
                    **tight,
                    'numerics.span_scheme': scheme,
                    'numerics.span_nodes': n,
                    'numerics.steps_per_cycle': s,
                }
            )
            for n, s in levels
        ]
        res = run_batch(params)
        q = {
            'thrust': [r.metrics.mean_thrust for r in res],
            'power': [r.metrics.mean_power for r in res],
            'tip': [DEG(r.metrics.tip_twist_amplitude) for r in res],
        }
        orders = {k: _order(v) for k, v in q.items()}
        ref = {k: v[-1] for k, v in q.items()}
        rows = []
        for i, ((n, s), r) in enumerate(zip(levels, res, strict=True)):
            rows.append(
                [
                    n,
                    r.steps_per_cycle,
                    f'{r.cycles_run}{"" if r.settled else "*"}',
                    f'{q["thrust"][i]:.7f}',
                    f'{100 * (q["thrust"][i] / ref["thrust"] - 1):+.3f}',
                    orders['thrust'][i],
                    f'{q["power"][i]:.6f}',
                    f'{100 * (q["power"][i] / ref["power"] - 1):+.3f}',
                    orders['power'][i],
                    f'{q["tip"][i]:.5f}',
                    f'{100 * (q["tip"][i] / ref["tip"] - 1):+.4f}',
                    orders['tip'][i],
                ]
            )
            del s
        text.append(f'**{name} set, {scheme} span scheme, refined in {kind}**')
        text.append('')
        text.append(
            _table(
                [
                    'span nodes',
                    'steps/cycle',
                    'cycles',
                    'mean thrust [N]',
                    'vs finest [%]',
                    'order',
                    'mean power [W]',
                    'vs finest [%]',
                    'order',
                    'tip twist ampl. [deg]',
                    'vs finest [%]',
                    'order',
                ],
                rows,
            )
        )
        text.append('')
    return '\n'.join(text)


def section_cg(cases: dict[str, ModelParams]) -> str:
    """What moving the centre of gravity forward does at the bench point (5 Hz)."""
    base = cases['bench']
    cgs = (0.5, 0.4, 0.3, 0.25, 0.2, 0.15, 0.1)
    rows = []
    for cg in cgs:
        res = run_batch(
            [
                base.with_values({'vehicle.cg_fraction': cg, 'kinematics.frequency': f})
                for f in (5.0, 6.0, 7.0, 8.0)
            ]
        )
        m5 = res[0].metrics
        rows.append(
            [
                cg,
                DEG(m5.tip_twist_max),
                DEG(m5.twist_phase),
                abs(math.tan(m5.twist_phase)),
                *(r.metrics.mean_thrust for r in res),
                max(r.cycles_run for r in res),
            ]
        )
    return _table(
        [
            'x_cg/c',
            'tip twist at 5 Hz [deg]',
            'phase at 5 Hz [deg]',
            'aero:inertia (phase)',
            'thrust 5 Hz [N]',
            'thrust 6 Hz [N]',
            'thrust 7 Hz [N]',
            'thrust 8 Hz [N]',
            'max cycles',
        ],
        rows,
    )


def section_figures(figures: Path) -> str:
    """Run ``model --out`` for both sets and keep a few figures (palette PNGs)."""
    keep = {
        'bench': (
            'fig09_twist_flap.png',
            'fig10_aoa.png',
            'fig11_twist_span.png',
            'fig12_aoa_span.png',
            'fig13_lift.png',
            'fig14_thrust.png',
            'fig15_power.png',
        ),
        'printed': ('fig09_twist_flap.png', 'fig11_twist_span.png', 'fig14_thrust.png'),
    }
    written = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, files in keep.items():
            out = Path(tmp) / name
            config = find_config(f'{"reference" if name == "printed" else name}_vehicle.yaml')
            with contextlib.redirect_stdout(io.StringIO()):
                rc = model_cli.main(['--params', str(config), '--out', str(out)])
            if rc != 0:
                msg = f'model --out failed for {name} (exit {rc})'
                raise RuntimeError(msg)
            for file in files:
                target = figures / f'{name}_{file}'
                _quantize(out / file, target)
                written.append(target)
    sizes = ', '.join(f'{p.name} {p.stat().st_size // 1024} kB' for p in written)
    return f'figures: {sizes}'


def _quantize(src: Path, dst: Path) -> None:
    """Copy a PNG as a 64-colour palette image (a third of the size, same look)."""
    try:
        from PIL import Image
    except ImportError:  # matplotlib depends on pillow, but stay usable without it
        shutil.copyfile(src, dst)
        return
    with Image.open(src) as im:
        im.convert('RGB').quantize(colors=64).save(dst, optimize=True)


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    tmp = path.with_suffix('.full.png')
    fig.savefig(tmp, dpi=90)
    _quantize(tmp, path)
    tmp.unlink()


SECTIONS: dict[str, Callable[..., str]] = {
    'snapshot': section_snapshot,
    'speed': section_speed,
    'frequency': section_frequency,
    'trends': section_trends,
    'cg': section_cg,
    'convergence': section_convergence,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Print the validation tables; write the figures."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument(
        '--figures', default=str(REPO / 'docs' / 'figures'), help='folder for the PNG figures'
    )
    parser.add_argument('--no-figures', action='store_true', help='tables only')
    parser.add_argument(
        '--only',
        choices=[*SECTIONS, 'figures'],
        action='append',
        help='run only these sections (repeatable)',
    )
    args = parser.parse_args(argv)
    figures = None if args.no_figures else Path(args.figures)
    if figures is not None:
        figures.mkdir(parents=True, exist_ok=True)
    cases = _cases()
    chosen = args.only or [*SECTIONS, 'figures']
    for name in chosen:
        print(f'## {name}\n')
        if name == 'figures':
            if figures is not None:
                print(section_figures(figures))
        elif name in ('frequency', 'trends'):
            print(SECTIONS[name](cases, figures))
        else:
            print(SECTIONS[name](cases))
        print()
        sys.stdout.flush()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
