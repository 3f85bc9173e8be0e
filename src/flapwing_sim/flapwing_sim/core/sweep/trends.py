"""The optimal-stiffness curve and the paper's trends read off a finished sweep."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.sweep.runner import SweepResult

FloatArray = NDArray[np.float64]
Table = dict[str, NDArray[Any]]

# |Spearman rank correlation| at or above which a trend counts as clear.
TREND_THRESHOLD = 0.5


# ------------------------------------------------------------------------------- optimum
@dataclass(frozen=True, eq=False)
class OptimumCurve:
    """Location of the maximum of a metric along the y axis, for every x value.

    Attributes:
        metric: Table column maximised, e.g. ``'thrust_coefficient'``.
        x_key: Key of the x axis.
        y_key: Key of the y axis (searched).
        x: x values, shape (nx,).
        y_opt: Refined y at the maximum, (nx,); NaN where no valid point.
        value_opt: Refined maximum value, (nx,); NaN where no valid point.
        index: Grid index iy of the best sample, (nx,); -1 where no valid point.
        interior: The best sample is not at an end of the y axis (so the maximum is bracketed
            and refined), (nx,).
    """

    metric: str
    x_key: str
    y_key: str
    x: FloatArray
    y_opt: FloatArray
    value_opt: FloatArray
    index: NDArray[np.intp]
    interior: NDArray[np.bool_]

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as null)."""
        return {
            'metric': self.metric,
            'x_key': self.x_key,
            'y_key': self.y_key,
            'x': _json_list(self.x),
            'y_opt': _json_list(self.y_opt),
            'value_opt': _json_list(self.value_opt),
            'index': self.index.tolist(),
            'interior': self.interior.tolist(),
        }


def _json_list(values: NDArray[Any]) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in values]


def parabola_vertex(u: FloatArray, v: FloatArray) -> tuple[float, float]:
    """Vertex (abscissa, value) of the parabola through three points (u non-uniform allowed)."""
    d0, d2 = u[1] - u[0], u[1] - u[2]
    den = d0 * (v[1] - v[2]) - d2 * (v[1] - v[0])
    if den == 0.0:
        return float(u[1]), float(v[1])
    us = u[1] - 0.5 * (d0 * d0 * (v[1] - v[2]) - d2 * d2 * (v[1] - v[0])) / den
    # Value of the Lagrange interpolant at the vertex.
    l0 = (us - u[1]) * (us - u[2]) / ((u[0] - u[1]) * (u[0] - u[2]))
    l1 = (us - u[0]) * (us - u[2]) / ((u[1] - u[0]) * (u[1] - u[2]))
    l2 = (us - u[0]) * (us - u[1]) / ((u[2] - u[0]) * (u[2] - u[1]))
    return float(us), float(l0 * v[0] + l1 * v[1] + l2 * v[2])


def optimum_curve(
    result: SweepResult, metric: str = 'thrust_coefficient', *, settled_only: bool = True
) -> OptimumCurve:
    """Optimal y per x value: argmax of ``metric`` along y with parabolic refinement.

    For the default grid this is the optimal-stiffness curve k_W*(f_R). The parabola through
    the best sample and its two neighbours is fitted in log10(y) for a log axis (linear
    otherwise); a maximum at an end of the axis is reported unrefined with ``interior`` False.

    Args:
        result: A sweep.
        metric: Column to maximise (e.g. ``'thrust_coefficient'``, ``'propulsive_efficiency'``).
        settled_only: Ignore cases that did not settle (their last cycle is not periodic).

    Returns:
        The curve.

    Raises:
        KeyError: Unknown column.
    """
    grid = result.grid
    values = result.grid_values(metric).astype(float)
    valid = np.isfinite(values)
    if settled_only:
        valid &= result.grid_values('settled').astype(bool)
    y = grid.y.values
    u = np.log10(y) if grid.y.log else y
    nx, ny = grid.shape
    y_opt = np.full(nx, np.nan)
    v_opt = np.full(nx, np.nan)
    index = np.full(nx, -1, dtype=np.intp)
    interior = np.zeros(nx, dtype=bool)
    for i in range(nx):
        if not valid[i].any():
            continue
        row = np.where(valid[i], values[i], -np.inf)
        j = int(np.argmax(row))
        index[i] = j
        y_opt[i], v_opt[i] = y[j], values[i, j]
        if 0 < j < ny - 1 and valid[i, j - 1] and valid[i, j + 1]:
            interior[i] = True
            us, vs = parabola_vertex(u[j - 1 : j + 2], values[i, j - 1 : j + 2])
            y_opt[i] = 10.0**us if grid.y.log else us
            v_opt[i] = vs
    return OptimumCurve(metric, grid.x.key, grid.y.key, grid.x.values, y_opt, v_opt, index,
                        interior)  # fmt: skip


# -------------------------------------------------------------------------------- trends
@dataclass(frozen=True)
class TrendCheck:
    """One trend of the map compared with what the paper reports.

    Attributes:
        name: Identifier, e.g. ``'efficiency_peak_vs_frequency'``.
        description: What is correlated with what.
        paper: What the paper reports (Section 8 / Figs. 18-19).
        expected: Sign the paper implies (+1 rises, -1 falls).
        statistic: Spearman rank correlation (NaN with fewer than 3 points).
        points: Number of points used.
        observed: ``'rises'``, ``'falls'`` or ``'no clear trend'`` (|rho| < 0.5).
        agrees: The observed direction is the paper's.
    """

    name: str
    description: str
    paper: str
    expected: int
    statistic: float
    points: int
    observed: str
    agrees: bool

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict."""
        out: dict[str, Any] = dict(self.__dict__)
        out['statistic'] = self.statistic if math.isfinite(self.statistic) else None
        return out


def spearman(a: Iterable[float], b: Iterable[float]) -> float:
    """Spearman rank correlation of two equal-length sequences (NaN for < 3 points)."""
    x = np.asarray(list(a), dtype=float)
    y = np.asarray(list(b), dtype=float)
    if x.size < 3:
        return math.nan
    from scipy.stats import rankdata

    rx, ry = rankdata(x), rankdata(y)
    sx, sy = rx.std(), ry.std()
    if sx == 0.0 or sy == 0.0:
        return 0.0
    return float(np.mean((rx - rx.mean()) * (ry - ry.mean())) / (sx * sy))


def _trend(
    name: str, description: str, paper: str, expected: int, a: FloatArray, b: FloatArray
) -> TrendCheck:
    ok = np.isfinite(a) & np.isfinite(b)
    rho = spearman(a[ok], b[ok])
    if not math.isfinite(rho) or abs(rho) < TREND_THRESHOLD:
        observed = 'no clear trend'
    else:
        observed = 'rises' if rho > 0 else 'falls'
    agrees = math.isfinite(rho) and expected * rho >= TREND_THRESHOLD
    return TrendCheck(name, description, paper, expected, rho, int(ok.sum()), observed, agrees)


def trend_checks(result: SweepResult, *, settled_only: bool = True) -> tuple[TrendCheck, ...]:
    """The paper's Section 8 trends, measured on the map (rank correlations).

    Rows are x values (f_R on the default grid), columns y values (k_W). Checks:

    * ``thrust_optimum_vs_x``: y at the C_F maximum (interior, C_F > 0) against x.
    * ``thrust_optimum_GJ_vs_x`` (y = k_W only): the physical stiffness GJ* = k_W* m f^2 S^1.5
      at that maximum against x.
    * ``efficiency_optimum_vs_x``: y at the eta_P maximum against x.
    * ``efficiency_peak_vs_x``: the maximum of eta_P over y against x.
    * ``peak_efficiency_vs_y``: the maximum of eta_P over x against y.
    * ``thrust_interior_maximum``: fraction of rows with positive thrust whose C_F maximum
      is interior (statistic = fraction, agrees if >= 0.9).

    Args:
        result: A sweep.
        settled_only: Ignore unsettled cases.

    Returns:
        The checks (see :class:`TrendCheck`).
    """
    grid = result.grid
    xk, yk = grid.x.key, grid.y.key
    x = grid.x.values
    ylog = np.log10 if grid.y.log else np.asarray
    thrust = optimum_curve(result, 'thrust_coefficient', settled_only=settled_only)
    eff = optimum_curve(result, 'propulsive_efficiency', settled_only=settled_only)
    good = thrust.interior & (thrust.value_opt > 0.0)
    checks = [
        _trend(
            'thrust_optimum_vs_x',
            f'{yk} at the thrust-coefficient maximum against {xk}',
            'optimal stiffness rises with frequency ("increasing frequency will result in more '
            'thrust coefficient, which corresponds to wing higher torsional stiffness")',
            +1,
            x[good],
            ylog(thrust.y_opt[good]),
        )
    ]
    if yk == 'k_W':
        f = result.grid_values('kinematics.frequency')[:, 0]
        m = result.grid_values('wing_mass')[:, 0]
        s = result.grid_values('wing_area')[:, 0]
        gj = thrust.y_opt * m * f * f * s**1.5
        checks.append(
            _trend(
                'thrust_optimum_GJ_vs_x',
                f'physical GJ* = k_W* m f^2 S^1.5 at the thrust maximum against {xk}',
                'the optimum frequency of a given wing rises as it gets stiffer',
                +1,
                x[good],
                np.log10(gj[good]),
            )
        )
    eff_ok = np.isfinite(eff.value_opt) & (eff.value_opt > 0.0)
    checks += [
        _trend(
            'efficiency_optimum_vs_x',
            f'{yk} at the propulsive-efficiency maximum against {xk}',
            'stiffness must change with frequency to stay efficient (direction implied: '
            'stiffer at higher frequency)',
            +1,
            x[eff.interior & eff_ok],
            ylog(eff.y_opt[eff.interior & eff_ok]),
        ),
        _trend(
            'efficiency_peak_vs_x',
            f'maximum over {yk} of the propulsive efficiency against {xk}',
            'efficiency decreases when frequency gets higher (Fig. 19)',
            -1,
            x[eff_ok],
            eff.value_opt[eff_ok],
        ),
    ]
    eta = result.grid_values('propulsive_efficiency').astype(float)
    if settled_only:
        eta = np.where(result.grid_values('settled').astype(bool), eta, np.nan)
    with np.errstate(all='ignore'):
        finite_cols = np.isfinite(eta).any(axis=0)
        col_peak = np.full(grid.y.size, np.nan)
        col_peak[finite_cols] = np.nanmax(eta[:, finite_cols], axis=0)
    ok_cols = np.isfinite(col_peak) & (col_peak > 0.0)
    checks.append(
        _trend(
            'peak_efficiency_vs_y',
            f'maximum over {xk} of the propulsive efficiency against {yk}',
            'peak propulsive efficiency rises with stiffness (Section 8, Conclusion)',
            +1,
            ylog(grid.y.values[ok_cols]),
            col_peak[ok_cols],
        )
    )
    rows = np.isfinite(thrust.value_opt) & (thrust.value_opt > 0.0)
    frac = float(np.mean(thrust.interior[rows])) if rows.any() else math.nan
    checks.append(
        TrendCheck(
            'thrust_interior_maximum',
            f'fraction of {xk} rows with positive thrust whose C_F maximum over {yk} is interior',
            'neither a membrane-soft nor a rigid wing gives useful thrust (interior optimum)',
            +1,
            frac,
            int(rows.sum()),
            'interior' if math.isfinite(frac) and frac >= 0.9 else 'not always interior',
            math.isfinite(frac) and frac >= 0.9,
        )
    )
    return tuple(checks)
