"""Spanwise discretisation of one wing: nodes, strip properties and the torsion operator.

The torsion beam (model.md "Torsion PDE") is discretised in weak form on nodes
``y_0 = 0 (root) < ... < y_{N-1} = b/2 (tip)``:

    M phi_tt = -GJ K0 phi + W tau,      M = diag(w_j I_Y(y_j)),  W = diag(w_j),

where ``w_j`` are quadrature weights, ``K0`` is the stiffness matrix for unit GJ and ``tau``
the applied twisting moment per unit span. The root node is clamped (removed from the
unknowns); the free tip is the natural boundary condition of the weak form.

Two schemes:

* ``gll``: one spectral element on Gauss-Lobatto-Legendre nodes (diagonal GLL-quadrature mass,
  exact stiffness, spectral accuracy for the smooth twist field). The default.
* ``uniform``: linear elements on equally spaced nodes with lumped (trapezoid) mass, i.e. the
  classic second-order central difference with a ghost node at the free tip.

The generalised eigenproblem ``K0 x = lambda M x`` is solved once per geometry; with uniform GJ
the eigenvectors do not depend on GJ, so the modal frequencies of any case are
``Omega_k = sqrt(GJ lambda_k)`` and the solver can change GJ live without re-factorising.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import legendre
from numpy.typing import NDArray

from flapwing_sim.core.params import VehicleParams

__all__ = ['SpanGrid', 'build_span', 'gll_nodes', 'lagrange_row']

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class SpanGrid:
    """Nodes, strip properties and modal torsion operator of one wing.

    All arrays have shape ``(N,)`` over the nodes (root first) unless stated.

    Attributes:
        scheme: ``'gll'`` or ``'uniform'``.
        y: Span stations [m].
        weights: Quadrature weights [m]; ``sum(weights * f)`` integrates ``f`` over the span.
        chord: Chord c(y) [m].
        mass_per_span: m' = rho_w c [kg/m].
        inertia_per_span: I_Y = rho_w c^3 / 3 [kg m] (plate about its leading edge).
        x_cg: Centre of gravity aft of the leading edge [m].
        x_ac: Aerodynamic centre aft of the leading edge [m].
        stiffness_unit: K0 for GJ = 1 over the unknown nodes 1..N-1, shape (N-1, N-1) [1/m].
        eigenvalues: lambda_k of K0 x = lambda M x, shape (N-1,) [1/(kg m^3)]; the modal
            frequencies are sqrt(GJ lambda_k) [rad/s].
        modes_out: Shape (N, N-1); ``phi = modes_out @ eta`` maps modal to nodal twist (root row
            zero).
        modes_in: Shape (N-1, N); ``g = modes_in @ tau`` maps the nodal moment per unit span to
            modal forces (root column zero).
        modes_project: Shape (N-1, N); ``eta = modes_project @ phi`` is the inverse of
            ``modes_out`` for nodal fields that vanish at the root.
        mid_row: Interpolation row, shape (N,): ``mid_row @ f`` is f at y = b/4.
    """

    scheme: str
    y: FloatArray
    weights: FloatArray
    chord: FloatArray
    mass_per_span: FloatArray
    inertia_per_span: FloatArray
    x_cg: FloatArray
    x_ac: FloatArray
    stiffness_unit: FloatArray
    eigenvalues: FloatArray
    modes_out: FloatArray
    modes_in: FloatArray
    modes_project: FloatArray
    mid_row: FloatArray

    @property
    def nodes(self) -> int:
        """Number of nodes N (root and tip included)."""
        return int(self.y.size)

    @property
    def half_span(self) -> float:
        """Half span b/2 [m]."""
        return float(self.y[-1])


def gll_nodes(order: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Gauss-Lobatto-Legendre nodes, weights and differentiation matrix on [-1, 1].

    Args:
        order: Polynomial order p >= 1 (p + 1 nodes).

    Returns:
        ``(x, w, D)``: nodes ascending, shape (p+1,); quadrature weights (exact for degree
        2p-1); differentiation matrix with ``(D @ f)_i = f'(x_i)`` for polynomials of degree p.
    """
    if order < 1:
        msg = f'GLL order must be >= 1, got {order}'
        raise ValueError(msg)
    coef = np.zeros(order + 1)
    coef[-1] = 1.0
    interior = np.sort(np.real(legendre.legroots(legendre.legder(coef))))
    x = np.concatenate(([-1.0], interior, [1.0]))
    p_n = legendre.legval(x, coef)
    w = 2.0 / (order * (order + 1) * p_n**2)
    diff = x[:, None] - x[None, :]
    np.fill_diagonal(diff, 1.0)
    d = (p_n[:, None] / p_n[None, :]) / diff
    np.fill_diagonal(d, 0.0)
    d[0, 0] = -order * (order + 1) / 4.0
    d[-1, -1] = order * (order + 1) / 4.0
    return np.asarray(x, dtype=float), np.asarray(w, dtype=float), np.asarray(d, dtype=float)


def lagrange_row(nodes: FloatArray, point: float) -> FloatArray:
    """Weights of the Lagrange interpolant through ``nodes`` evaluated at ``point``.

    Args:
        nodes: Distinct nodes, shape (N,).
        point: Evaluation point.

    Returns:
        Row r, shape (N,), with ``r @ f(nodes) = p(point)`` for the degree N-1 interpolant.
    """
    hit = np.isclose(nodes, point, rtol=0.0, atol=1e-14 * max(1.0, float(np.ptp(nodes))))
    if hit.any():
        return hit.astype(float) / hit.sum()
    diff = nodes[:, None] - nodes[None, :]
    np.fill_diagonal(diff, 1.0)
    bary = 1.0 / diff.prod(axis=1)  # barycentric weights
    terms = bary / (point - nodes)
    return np.asarray(terms / terms.sum(), dtype=float)


def build_span(vehicle: VehicleParams, nodes: int, scheme: str = 'gll') -> SpanGrid:
    """Discretise one wing of a vehicle.

    Args:
        vehicle: Geometry, mass and section offsets (GJ is not used: operators are per unit GJ).
        nodes: Number of nodes N >= 3 including root and tip.
        scheme: ``'gll'`` or ``'uniform'``.

    Returns:
        The (cached, immutable) grid.
    """
    return _build_span(
        vehicle.half_span,
        vehicle.root_chord,
        vehicle.tip_chord_effective,
        vehicle.areal_density,
        vehicle.cg_fraction,
        vehicle.ac_fraction,
        nodes,
        scheme,
    )


@functools.lru_cache(maxsize=64)
def _build_span(
    half_span: float,
    root_chord: float,
    tip_chord: float,
    areal_density: float,
    cg_fraction: float,
    ac_fraction: float,
    nodes: int,
    scheme: str,
) -> SpanGrid:
    if nodes < 3:
        msg = f'span grid needs >= 3 nodes, got {nodes}'
        raise ValueError(msg)
    if scheme == 'gll':
        x, wq, d = gll_nodes(nodes - 1)
        y = (x + 1.0) * (half_span / 2.0)
        weights = wq * (half_span / 2.0)
        d = d * (2.0 / half_span)
        # Exact stiffness: integrand phi' psi' has degree 2p-2 <= 2p-1 (GLL exactness).
        k_full = d.T @ (weights[:, None] * d)
        mid_row = lagrange_row(y, half_span / 2.0)
    elif scheme == 'uniform':
        y = np.linspace(0.0, half_span, nodes)
        h = y[1] - y[0]
        weights = np.full(nodes, h)
        weights[[0, -1]] = h / 2.0
        k_full = (
            np.diag(np.full(nodes, 2.0 / h))
            - np.diag(np.full(nodes - 1, 1.0 / h), 1)
            - np.diag(np.full(nodes - 1, 1.0 / h), -1)
        )
        k_full[0, 0] = k_full[-1, -1] = 1.0 / h
        mid_row = np.array([np.interp(half_span / 2.0, y, e) for e in np.eye(nodes)])
    else:
        msg = f'unknown span scheme {scheme!r} (expected gll or uniform)'
        raise ValueError(msg)
    # Linear taper root -> tip (model.md "Strip geometry and mass").
    chord = root_chord + (tip_chord - root_chord) * (y / half_span)
    mass = areal_density * chord
    inertia = areal_density * chord**3 / 3.0
    k0 = k_full[1:, 1:]  # clamped root: drop node 0
    m_diag = weights[1:] * inertia[1:]
    s = 1.0 / np.sqrt(m_diag)
    lam, q = np.linalg.eigh(s[:, None] * k0 * s[None, :])
    lam = np.maximum(lam, 0.0)
    modes_out = np.zeros((nodes, nodes - 1))
    modes_out[1:, :] = s[:, None] * q
    modes_in = np.zeros((nodes - 1, nodes))
    modes_in[:, 1:] = (q.T * s[None, :]) * weights[None, 1:]
    modes_project = np.zeros((nodes - 1, nodes))
    modes_project[:, 1:] = q.T / s[None, :]
    x_cg = cg_fraction * chord
    x_ac = ac_fraction * chord
    for a in (
        y,
        weights,
        chord,
        mass,
        inertia,
        x_cg,
        x_ac,
        k0,
        lam,
        modes_out,
        modes_in,
        modes_project,
        mid_row,
    ):
        a.setflags(write=False)
    return SpanGrid(
        scheme=scheme,
        y=y,
        weights=weights,
        chord=chord,
        mass_per_span=mass,
        inertia_per_span=inertia,
        x_cg=x_cg,
        x_ac=x_ac,
        stiffness_unit=k0,
        eigenvalues=lam,
        modes_out=modes_out,
        modes_in=modes_in,
        modes_project=modes_project,
        mid_row=mid_row,
    )
