"""The model core as the identification's wing: settled cycles per wing point and frequency.

numpy/scipy/stdlib only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from flapwing_sim.core.bench import backlash_window, cycle_harmonics, cycle_peak
from flapwing_sim.core.identify.specs import GJ_KEY, STROKE_KEY, U_KEY, IdentifyError
from flapwing_sim.core.params import ModelParams
from flapwing_sim.errors import ParameterError

__all__ = ['MODEL_STEPS_PER_CYCLE', 'Wave', 'WingModel', 'apply_wing']

ComplexArray = npt.NDArray[np.complex128]

# Model steps per cycle of the fit. The model's discretisation error must stay below what a
# run's data resolve: against the virtual bench (its physics at 256 steps) the reduced
# chi-square of the fit was 177 at 64 steps, 5.6 at 128, 2.85 at 256 and 2.82 at 512, and GJ
# came out 8.9 standard errors off at 64 steps and 2.1-2.3 at 256 and 512. 512 adding nothing
# shows 256 is converged (not the bench's own discretisation matched). With the compiled kernel
# the fit takes about as long as at 64 (2.3-2.8 s for a 7-step run).
MODEL_STEPS_PER_CYCLE: Final = 256


@dataclass(frozen=True, eq=False)
class Wave:
    """One settled model cycle, reduced to what the bench model needs.

    Attributes:
        thrust: Harmonics of the model thrust [N], (K + 1,).
        window: Harmonics of the backlash window [-], (K + 1,).
        peak: Peak |thrust| of the cycle [N].
        lift: Harmonics of the model lift [N], (K + 1,).
        mean_power: Mean mechanical wing power [W].
        settled: The run settled.
        power: Harmonics of the mechanical wing power [W], (K + 1,).
    """

    thrust: ComplexArray
    window: ComplexArray
    peak: float
    lift: ComplexArray
    mean_power: float
    settled: bool
    power: ComplexArray


def apply_wing(params: ModelParams, values: Mapping[str, float]) -> ModelParams:
    """``params`` with the wing values set (the stroke amplitude about the mean stroke angle)."""
    vals = dict(values)
    amp = vals.pop(STROKE_KEY, None)
    if amp is not None:
        mean = 0.5 * (params.kinematics.stroke_up_deg + params.kinematics.stroke_down_deg)
        vals['kinematics.stroke_up_deg'] = mean + amp
        vals['kinematics.stroke_down_deg'] = mean - amp
    return params.with_values(vals) if vals else params


class WingModel:
    """Settled cycles per (U, GJ, extra wing values..., f), cached.

    Runs :func:`flapwing_sim.core.simulation.run_batch` (public core API) with
    ``numerics.steps_per_cycle`` and the number of cycles fixed (a count that varied with the
    parameters would make the misfit jump).

    Args:
        params: The model prior (geometry, air data, numerics).
        steps_per_cycle: Fixed steps per cycle.
        cycles: Fixed number of cycles run from rest.
        n_harmonics: Harmonics kept.
        extra_keys: Wing keys beyond U and GJ that a key tuple carries (between GJ and f).
    """

    def __init__(
        self, params: ModelParams, *, steps_per_cycle: int = MODEL_STEPS_PER_CYCLE,
        cycles: int = 15, n_harmonics: int = 16, extra_keys: Sequence[str] = (),
    ) -> None:  # fmt: skip
        if 2 * n_harmonics + 2 > steps_per_cycle:
            msg = (
                f'n_harmonics={n_harmonics} needs steps_per_cycle >= {2 * n_harmonics + 2}, '
                f'got {steps_per_cycle}'
            )
            raise ParameterError(msg)
        self.params = params.with_values({'numerics.steps_per_cycle': steps_per_cycle})
        self.cycles = cycles
        self.n_harmonics = n_harmonics
        self.extra_keys = tuple(extra_keys)
        self.runs = 0
        self._cache: dict[tuple[float, ...], Wave] = {}

    def waves(self, keys: Sequence[tuple[float, ...]]) -> list[Wave]:
        """Settled-cycle summaries for ``(U, GJ, *extra, f)`` keys; missing ones run as a batch.

        Raises:
            IdentifyError: A model run diverged or a value is outside the model's ranges.
        """
        from flapwing_sim.core.simulation import run_batch

        keys = [tuple(float(v) for v in k) for k in keys]
        todo = list(dict.fromkeys(k for k in keys if k not in self._cache))
        if todo:
            names = (U_KEY, GJ_KEY, *self.extra_keys)
            try:
                cases = [
                    apply_wing(
                        self.params,
                        {**dict(zip(names, k[:-1], strict=True)), 'kinematics.frequency': k[-1]},
                    )
                    for k in todo
                ]
            except ParameterError as err:
                raise IdentifyError(str(err)) from err
            results = run_batch(cases, cycles=self.cycles)
            self.runs += len(cases)
            for key, res in zip(todo, results, strict=True):
                if res.error:
                    msg = f'model run at {dict(zip((*names, "f"), key, strict=True))} failed: '
                    raise IdentifyError(msg + str(res.error))
                w = res.waveform
                k = self.n_harmonics
                self._cache[key] = Wave(
                    thrust=cycle_harmonics(w.thrust, k),
                    window=cycle_harmonics(backlash_window(w.phase), k),
                    peak=cycle_peak(w.thrust),
                    lift=cycle_harmonics(w.lift, k),
                    mean_power=float(np.mean(w.power)),
                    settled=bool(res.settled),
                    power=cycle_harmonics(w.power, k),
                )
        return [self._cache[k] for k in keys]
