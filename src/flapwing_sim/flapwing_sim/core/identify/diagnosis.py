"""When the residual check fails: which key, freed, explains the data?

The fixed model (the prior's wing keys, the bench terms the joint fit holds) is refitted with
each candidate key freed in turn (:func:`candidate_keys`: the wing keys of
:data:`~.specs.CANDIDATE_WING_KEYS` and every load-bench term not already free): a bench term
from the fixed model's own solution, a wing key from a new scan over (U, GJ) and the key
(:data:`SCAN_FRACTIONS` of its range and the prior's value). A candidate explains the data
when its refit passes the residual check; of those, the one with the lowest information
criterion (BIC ``chi^2 + p ln n`` by default, AIC ``chi^2 + 2 p``; the residuals are whitened,
so ``chi^2 = -2 ln L + const``) is chosen when it is below the fixed model's and the fixed
model failed the check (when it passes, none is chosen). A refit that
fails is reported with its error, never raised.

numpy/scipy/stdlib only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import numpy.typing as npt

from flapwing_sim.core.identify.fit import Prepared, _prior_value, fit_prepared
from flapwing_sim.core.identify.results import Diagnosis, Identification, IdentifyOptions
from flapwing_sim.core.identify.specs import (
    CANDIDATE_WING_KEYS,
    LOAD_BENCH_KEYS,
    SPECS,
    IdentifyError,
)
from flapwing_sim.core.params import ModelParams

__all__ = ['SCAN_FRACTIONS', 'candidate_keys', 'diagnose']

SCAN_FRACTIONS = (0.15, 0.35, 0.65, 0.85)
"""Where in a candidate wing key's range the diagnosis's scan starts (and at the prior)."""


def candidate_keys(options: IdentifyOptions) -> tuple[str, ...]:
    """The keys the diagnosis frees in turn: wing candidates, then the fixed load-bench terms."""
    wing = [k for k in CANDIDATE_WING_KEYS if k not in options.free_wing]
    bench = [k for k in LOAD_BENCH_KEYS if k not in options.free_bench]
    return (*wing, *bench)


def diagnose(
    prep: Prepared,
    prior: ModelParams,
    base: Identification,
    say: Callable[[str], None] = lambda _text: None,
) -> Diagnosis:
    """Refit with each candidate freed; see the module docstring.

    Args:
        prep: The prepared data of the fixed model's fit.
        prior: The model prior.
        base: The fixed model's identification (its solution is the refits' start).
        say: Progress.
    """
    opt = prep.options
    name = opt.criterion
    candidates: dict[str, dict[str, Any]] = {}
    base_keys = list(base.fitted_keys)
    base_p = np.array([base.parameters[k].value for k in base_keys])
    for key in candidate_keys(opt):
        say(f'identify: diagnosis: refitting with {key} free')
        grid: dict[str, list[float]] | None = None
        start: npt.NDArray[np.float64] | None = None
        if key.startswith('bench.'):
            cand = replace(opt, free_bench=(*opt.free_bench, key), diagnose=False)
            start = np.concatenate([base_p, [getattr(opt.bench, key.split('.', 1)[1])]])
        else:
            # A wing key: the fixed model's solution may be far from the freed one (it bent
            # U and the bench to fit a wrong wing), so the scan starts again, over the key too.
            cand = replace(opt, free_wing=(*opt.free_wing, key), diagnose=False)
            spec = SPECS[key]
            span = spec.high - spec.low
            values = {_prior_value(prior, key), *(spec.low + span * f for f in SCAN_FRACTIONS)}
            grid = {key: sorted(values)}
        try:
            res = fit_prepared(prep, prior, options=cand, start=start, extra_grid=grid)
        except IdentifyError as err:
            candidates[key] = {
                'criterion': None, 'delta': None, 'residual_check': False, 'value': None,
                'stderr': None, 'note': f'refit failed: {err}',
            }  # fmt: skip
            continue
        est = res.parameters[key]
        candidates[key] = {
            'criterion': float(res.criterion),
            'delta': float(res.criterion - base.criterion),
            'residual_check': bool(res.residual_ok),
            'value': float(est.value),
            'stderr': float(est.stderr),
            'note': res.residual_note,
        }
    ok = {
        k: c for k, c in candidates.items()
        if c['residual_check'] and c['delta'] is not None and c['delta'] < 0
    }  # fmt: skip
    # Nothing is chosen when the fixed model passes: a freed key then only trades a little
    # misfit against its penalty (on a correct model a refit may find 0.25001 for a true 0.25
    # and a slightly lower BIC; that is not a diagnosis).
    chosen = min(ok, key=lambda k: ok[k]['criterion']) if ok and not base.residual_ok else None
    value = stderr = math.nan
    if chosen is not None:
        value, stderr = candidates[chosen]['value'], candidates[chosen]['stderr']
    diag = Diagnosis(name, float(base.criterion), candidates, chosen, value, stderr)
    say(f'identify: diagnosis: {diag.sentence()}')
    return diag
