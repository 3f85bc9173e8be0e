"""Evaluation of a stiffness schedule against the best fixed wing, along a frequency programme.

:func:`evaluate_programme` runs the model along the programme with the scheduled stiffness
(:meth:`~flapwing_sim.core.schedule.Schedule.lookup`) and with every fixed stiffness of a grid
(a :class:`~flapwing_sim.core.schedule.DesignSpace`, which a schedule computed over the same
frequencies can share); :class:`ProgrammeEvaluation` gives per-frequency and programme means of
thrust and power, propulsive efficiency, the best fixed GJ over the whole programme (by the
schedule's objective) and the gain of the schedule over it in percent. Programme means weight
every frequency equally (the same dwell time at each step): eta_P(programme) =
mean_f(F_X) U / mean_f(P) (definitions: :mod:`flapwing_sim.core.groups`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.schedule import (
    COARSE_POINTS,
    CaseMetrics,
    DesignSpace,
    FloatArray,
    Schedule,
    default_fixed_grid,
    design_space,
    evaluate_cases,
    num_or_none,
)
from flapwing_sim.errors import ParameterError

__all__ = ['ProgrammeEvaluation', 'evaluate_programme', 'programme_means']


@dataclass(frozen=True, eq=False)
class ProgrammeEvaluation:
    """The model along a frequency programme: schedule vs every fixed GJ of a grid.

    Attributes:
        objective: Objective used to pick the best fixed GJ (the schedule's).
        design: The fixed-GJ runs over the programme frequencies.
        scheduled: Runs with the scheduled GJ at each programme frequency, (nf,).
        best_index: Index j of the best fixed GJ over the whole programme (-1: none valid).
        forward_speed: U [m/s].
        schedule: The schedule evaluated.
    """

    objective: str
    design: DesignSpace
    scheduled: CaseMetrics
    best_index: int
    forward_speed: float
    schedule: Schedule

    @property
    def frequency(self) -> FloatArray:
        """Programme frequencies [Hz], (nf,)."""
        return self.design.frequency

    def best_fixed(self) -> CaseMetrics | None:
        """Metrics of the best fixed GJ along the programme, (nf,) each."""
        return None if self.best_index < 0 else self.design.column(self.best_index)

    def summary(self) -> dict[str, Any]:
        """Per-frequency rows and programme totals, JSON-ready (NaN as None)."""
        best = self.best_fixed()
        obj = self.objective
        rows = []
        for i, f in enumerate(self.frequency):
            row: dict[str, Any] = {
                'frequency_hz': float(f),
                'schedule': _case_row(self.scheduled, i),
            }
            if best is not None:
                row['best_fixed'] = _case_row(best, i)
                row['gain_percent'] = _gain(
                    self.scheduled.objective(obj)[i], best.objective(obj)[i]
                )
            rows.append(row)
        sched_prog = programme_means(self.scheduled, self.forward_speed)
        out: dict[str, Any] = {
            'objective': obj,
            'forward_speed': self.forward_speed,
            'frequencies_hz': [float(f) for f in self.frequency],
            'fixed_stiffness_grid': [float(g) for g in self.design.stiffness],
            'per_frequency': rows,
            'programme': {'schedule': sched_prog},
            'best_fixed_stiffness': None,
        }
        if best is not None:
            best_prog = programme_means(best, self.forward_speed)
            out['best_fixed_stiffness'] = float(self.design.stiffness[self.best_index])
            out['programme']['best_fixed'] = best_prog
            for key, name in (
                ('gain_percent', obj),
                ('gain_thrust_percent', 'mean_thrust'),
                ('gain_power_percent', 'mean_power'),
                ('gain_efficiency_percent', 'propulsive_efficiency'),
            ):
                out['programme'][key] = _gain(_nan(sched_prog[name]), _nan(best_prog[name]))
        return out


def _nan(v: float | None) -> float:
    return math.nan if v is None else float(v)


def _case_row(m: CaseMetrics, i: int) -> dict[str, Any]:
    return {
        'torsional_stiffness': float(m.torsional_stiffness[i]),
        'mean_thrust': num_or_none(float(m.mean_thrust[i])),
        'mean_power': num_or_none(float(m.mean_power[i])),
        'propulsive_efficiency': num_or_none(float(m.propulsive_efficiency[i])),
        'thrust_coefficient': num_or_none(float(m.thrust_coefficient[i])),
        'settled': bool(m.settled[i]),
    }


def _gain(new: float, ref: float) -> float | None:
    if not (math.isfinite(new) and math.isfinite(ref)) or ref == 0.0:
        return None
    return 100.0 * (new - ref) / abs(ref)


def programme_means(m: CaseMetrics, forward_speed: float) -> dict[str, Any]:
    """Programme means, every frequency weighted equally (equal dwell per step).

    Returns:
        ``mean_thrust`` [N], ``mean_power`` [W], ``propulsive_efficiency`` = mean F_X U / mean P
        and ``thrust_coefficient`` = mean of C_F [-] (None where undefined or a case did not
        settle), and ``settled`` (all cases settled).
    """
    thrust = float(np.mean(m.mean_thrust))
    power = float(np.mean(m.mean_power))
    ok = bool(np.all(m.settled))
    eta = thrust * forward_speed / power if power > 0.0 and forward_speed > 0.0 else math.nan
    cf = float(np.mean(m.thrust_coefficient))
    return {
        'mean_thrust': num_or_none(thrust) if ok else None,
        'mean_power': num_or_none(power) if ok else None,
        'propulsive_efficiency': num_or_none(eta) if ok else None,
        'thrust_coefficient': num_or_none(cf) if ok else None,
        'settled': ok,
    }


def evaluate_programme(
    base: ModelParams,
    schedule: Schedule,
    frequencies: ArrayLike,
    fixed_stiffness: ArrayLike | None = None,
    *,
    design: DesignSpace | None = None,
    workers: int = 1,
) -> ProgrammeEvaluation:
    """Run the programme with the scheduled GJ and with every fixed GJ of a grid.

    The best fixed GJ is the grid value whose programme objective (see
    :func:`programme_means`; only GJ values settled at every frequency qualify) is highest.

    Args:
        base: Vehicle, flight and numerics (the schedule's normally).
        schedule: The schedule (looked up at each programme frequency, :meth:`Schedule.lookup`).
        frequencies: Programme f [Hz], (nf,).
        fixed_stiffness: Fixed GJ grid [N m^2], (ng,) (default :func:`default_fixed_grid`).
        design: The fixed grid already run over these frequencies (then not rerun).
        workers: Processes for the model runs.

    Returns:
        The evaluation.

    Raises:
        ParameterError: Empty inputs, values out of range, or a design over other frequencies.
    """
    f = np.asarray(frequencies, dtype=float).reshape(-1)
    if design is None:
        g = (
            default_fixed_grid(base, f, COARSE_POINTS, schedule.limits)
            if fixed_stiffness is None
            else np.asarray(fixed_stiffness, dtype=float)
        )
        design = design_space(base, f, g, workers=workers)
    elif not np.array_equal(design.frequency, f):
        msg = 'design space: its frequencies differ from the programme frequencies'
        raise ParameterError(msg)
    scheduled = evaluate_cases(base, f, schedule.lookup(f), workers=workers)
    obj = schedule.objective
    best, best_val = -1, -math.inf
    for j in range(design.stiffness.size):
        val = programme_means(design.column(j), base.flight.forward_speed)[obj]
        if val is not None and val > best_val:
            best, best_val = j, val
    return ProgrammeEvaluation(
        objective=obj,
        design=design,
        scheduled=scheduled,
        best_index=best,
        forward_speed=base.flight.forward_speed,
        schedule=schedule,
    )
