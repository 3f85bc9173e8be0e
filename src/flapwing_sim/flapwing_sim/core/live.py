"""The live model: a stepping object for real-time publishing, with the step of the runs.

:class:`WingSimulation` advances one vehicle by any duration (``advance``, ``advance_block``);
the flap phase is integrated, so ``set_operating_point(frequency=...)`` keeps the flap angle
continuous and ``set_phase`` follows a measured rig phase; completed cycles come out of a
built-in :class:`~flapwing_sim.core.metrics.CycleAnalyzer`.

Long runs: after every block the whole cycles are taken out of the solver's phase and the whole
seconds out of its time (:meth:`WingSimulation._rebase`) and counted in integers, so the
numbers the kernel steps with stay below 2 pi (plus one block) and 1 s whatever the run's
length. A run after 24 h at 10 Hz (864,000 cycles) therefore computes its cycles bit for bit
like a fresh one (tests/unit/sim/test_long_run.py); without that the phase reached 5.4e6 rad,
whose float spacing (9e-10 rad) entered every flap angle, and the model time 86,400 s
(spacing 1.5e-11 s), to which each block's step was added with that rounding.

Its time step is the one :func:`~flapwing_sim.core.simulation.run_batch` settles on: a live
run cannot start again from t = 0 when the step guard (:mod:`flapwing_sim.core.stepguard`)
finds a spurious oscillation, so an offline run of the same case
(:func:`live_steps_per_cycle`) picks the steps per cycle first, and again when a live value
other than a followed frequency changes. Without that, a forward centre of gravity published
397-406 deg of tip twist and -1.33 N at x_cg = 0, GJ = 0.16 N m^2 where the converged answer
is 14 deg and +0.33 N (known issue 1).

A followed frequency (``set_operating_point(frequency=..., probe_step=False)``, the rig's, many
times a second) is not probed: the probed refinement jumps between 1x and 8x within 1-2 % of f
in the chaotic and pitch-undamped corners, so no drift allowance would be safe, and a probe
costs 3-800 ms. Instead every completed cycle is checked live: when the high-band fraction of
its tip twist at the internal steps exceeds :data:`~flapwing_sim.core.stepguard.FINAL_FRACTION`
(the runs' test of a returned cycle), the steps per cycle double from the next call on (up to
8x; :attr:`WingSimulation.live_refinements` counts them). Measured at x_cg = 0.02 c, GJ =
0.16 N m^2: 20 cycles at 1x (fraction 0.48), then at 4x the next cycle's fraction is 1e-3 and
the twist returns to the converged cycle within about 20 cycles.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.metrics import CycleAnalyzer, CycleMetrics
from flapwing_sim.core.params import ModelParams
from flapwing_sim.core.simulation import run_batch
from flapwing_sim.core.solver import SolverOutputs, StateRecord, TorsionSolver, steps_per_cycle
from flapwing_sim.core.stepguard import FINAL_FRACTION, MAX_REFINE, high_band_fraction
from flapwing_sim.errors import SolverError

__all__ = [
    'LIVE_KEYS',
    'SampleBlock',
    'WingSample',
    'WingSimulation',
    'live_steps_per_cycle',
]

FloatArray = NDArray[np.float64]
TWO_PI = 2.0 * math.pi

# Probed parameter sets kept, with their steps per cycle or the guard's error.
_PROBE_CACHE_SIZE = 256
_PROBES: dict[ModelParams, int | str] = {}
_PROBES_LOCK = threading.Lock()
_FREQUENCY = 'kinematics.frequency'
# Tip-twist samples of an unfinished cycle kept at most for the live check (f = 0 never closes
# a cycle).
_MAX_CYCLE_SAMPLES = 1 << 16


def live_steps_per_cycle(params: ModelParams) -> int:
    """Steps per cycle a live simulation of ``params`` must use (the step of the runs).

    The steps per cycle of a :func:`~flapwing_sim.core.simulation.run_batch` run of the case:
    the automatic count, doubled while the step guard or the step check rejects it or the
    state turns non-finite. The run costs what an offline run costs (3-4 ms for the reference
    and bench vehicles, 15-85 ms for refined cases, up to seconds in extreme corners; at most
    ``numerics.max_cycles`` cycles per level); results, failures included, are cached per
    parameter set.

    Raises:
        SolverError: No step up to 8x the automatic count gives a trustworthy cycle (the
            message names the parameters and what to raise).
    """
    with _PROBES_LOCK:
        cached = _PROBES.get(params)
    if cached is None:
        (result,) = run_batch([params])
        cached = result.steps_per_cycle if result.error is None else result.error
        with _PROBES_LOCK:
            if len(_PROBES) >= _PROBE_CACHE_SIZE:
                _PROBES.pop(next(iter(_PROBES)), None)
            _PROBES[params] = cached
    if isinstance(cached, str):
        msg = f'no trustworthy time step for the live model: {cached}'
        raise SolverError(msg)
    return cached


# Keys that may change while a simulation runs (geometry and resolution may not).
LIVE_KEYS = {
    'frequency': 'kinematics.frequency',
    'forward_speed': 'flight.forward_speed',
    'torsional_stiffness': 'vehicle.torsional_stiffness',
    'descent_speed': 'flight.descent_speed',
    'air_density': 'flight.air_density',
}


# --------------------------------------------------------------------------- live stepping
@dataclass(frozen=True, eq=False)
class WingSample:
    """One output sample of the live model; loads are vehicle totals (both wings), SI.

    Attributes:
        time: Model time t [s].
        phase: Flap phase wrapped to [0, 2 pi) [rad].
        cycle_index: Completed flap cycles, floor(theta / 2 pi).
        frequency: Flapping frequency f [Hz].
        flap_angle: gamma [rad].
        flap_rate: gamma_dot [rad/s].
        flap_acceleration: gamma_ddot [rad/s^2].
        span_stations: y of the span nodes [m], shape (N,).
        twist: phi at the nodes [rad], (N,).
        twist_rate: phi_t [rad/s], (N,).
        angle_of_attack: alpha [rad], (N,).
        thrust: F_X [N].
        thrust_inertial: Inertial part of F_X [N].
        lift: F_Z [N].
        hinge_moment: Hinge moment, both wings [N m].
        power: Mechanical power into both wings [W].
        mid_twist: phi at y = b/4 [rad].
        completed_cycle: Metrics of the most recent cycle completed during the call, or None.
    """

    time: float
    phase: float
    cycle_index: int
    frequency: float
    flap_angle: float
    flap_rate: float
    flap_acceleration: float
    span_stations: FloatArray
    twist: FloatArray
    twist_rate: FloatArray
    angle_of_attack: FloatArray
    thrust: float
    thrust_inertial: float
    lift: float
    hinge_moment: float
    power: float
    mid_twist: float
    completed_cycle: CycleMetrics | None = None

    @property
    def tip_twist(self) -> float:
        """Twist at the tip [rad]."""
        return float(self.twist[-1])


@dataclass(frozen=True, eq=False)
class SampleBlock:
    """Consecutive output samples of the live model as arrays (``K`` samples, ``N`` nodes).

    The fields of :class:`WingSample`, one row per sample, plus the cycles completed while
    they were computed. Loads are vehicle totals (both wings), SI.

    Attributes:
        time: t [s], shape (K,).
        phase: Flap phase wrapped to [0, 2 pi) [rad], (K,).
        cycle_index: floor(theta / 2 pi), (K,) int.
        frequency: f [Hz] (one value: the block is computed at one operating point).
        flap_angle, flap_rate, flap_acceleration: gamma [rad], [rad/s], [rad/s^2], (K,).
        span_stations: y [m], (N,).
        twist, twist_rate, angle_of_attack: phi [rad], phi_t [rad/s], alpha [rad], (K, N).
        thrust, thrust_inertial, lift: F_X, its inertial part, F_Z [N], (K,).
        hinge_moment: [N m], (K,).
        power: Mechanical power [W], (K,).
        mid_twist: phi at y = b/4 [rad], (K,).
        cycles: Metrics of the cycles completed in the block, oldest first.
        cycle_rows: For each of ``cycles``, the sample in whose interval it completed.
    """

    time: FloatArray
    phase: FloatArray
    cycle_index: NDArray[np.int64]
    frequency: float
    flap_angle: FloatArray
    flap_rate: FloatArray
    flap_acceleration: FloatArray
    span_stations: FloatArray
    twist: FloatArray
    twist_rate: FloatArray
    angle_of_attack: FloatArray
    thrust: FloatArray
    thrust_inertial: FloatArray
    lift: FloatArray
    hinge_moment: FloatArray
    power: FloatArray
    mid_twist: FloatArray
    cycles: tuple[CycleMetrics, ...] = ()
    cycle_rows: tuple[int, ...] = ()

    def __len__(self) -> int:
        return int(self.time.shape[0])

    def samples(self) -> list[WingSample]:
        """The block as :class:`WingSample` objects, oldest first.

        ``completed_cycle`` of a sample is the most recent cycle completed in its interval.
        """
        latest: dict[int, CycleMetrics] = dict(zip(self.cycle_rows, self.cycles, strict=True))
        scalars = zip(self.time.tolist(), self.phase.tolist(), self.cycle_index.tolist(),
                      self.flap_angle.tolist(), self.flap_rate.tolist(),
                      self.flap_acceleration.tolist(), self.thrust.tolist(),
                      self.thrust_inertial.tolist(), self.lift.tolist(),
                      self.hinge_moment.tolist(), self.power.tolist(), self.mid_twist.tolist(),
                      strict=True)  # fmt: skip
        out = []
        for i, (t, th, k, ga, gr, gc, fx, fi, fz, mh, pw, mt) in enumerate(scalars):
            out.append(
                WingSample(
                    time=t,
                    phase=th,
                    cycle_index=k,
                    frequency=self.frequency,
                    flap_angle=ga,
                    flap_rate=gr,
                    flap_acceleration=gc,
                    span_stations=self.span_stations,
                    twist=self.twist[i].copy(),
                    twist_rate=self.twist_rate[i].copy(),
                    angle_of_attack=self.angle_of_attack[i].copy(),
                    thrust=fx,
                    thrust_inertial=fi,
                    lift=fz,
                    hinge_moment=mh,
                    power=pw,
                    mid_twist=mt,
                    completed_cycle=latest.get(i),
                )
            )
        return out


class WingSimulation:
    """The model of one vehicle stepped in real time or faster (used by the simulator node).

    Args:
        params: Model parameters.

    Raises:
        SolverError: No trustworthy step for these parameters (:func:`live_steps_per_cycle`).
    """

    def __init__(self, params: ModelParams) -> None:
        self._refine = live_steps_per_cycle(params) // steps_per_cycle(params)
        self.live_refinements = 0
        self.last_high_band_fraction = math.nan
        self._cycle_tip: list[FloatArray] = []
        self._params = params
        self._solver = TorsionSolver([params])
        self._mid_row = self._solver.grid.mid_row
        self.analyzer = CycleAnalyzer(params)
        self._completed: list[CycleMetrics] = []
        self._records: dict[int, StateRecord] = {}
        # Whole cycles and seconds taken out of the solver's phase and time (long runs).
        self._cycle_base = 0
        self._time_base = 0

    @property
    def params(self) -> ModelParams:
        """Current parameters (operating-point changes included)."""
        return self._params

    @property
    def time(self) -> float:
        """Model time [s] (whole seconds counted exactly, the rest < 1 s as a float)."""
        return self._time_base + float(self._solver.time[0])

    @property
    def phase(self) -> float:
        """Unwrapped flap phase theta [rad] (its float spacing grows with the run's length)."""
        return self._cycle_base * TWO_PI + float(self._solver.phase[0])

    @property
    def cycle_count(self) -> int:
        """Completed flap cycles, floor(theta / 2 pi), counted exactly."""
        return self._cycle_base + math.floor(float(self._solver.phase[0]) / TWO_PI + 1e-9)

    def offset_clock(self, cycles: int, seconds: int) -> None:
        """Count ``cycles`` more flap cycles and ``seconds`` more model time, state unchanged.

        What a run that long would have counted: the stepping itself does not change (it never
        sees the whole cycles and seconds). For tests of long runs, and for a simulation that
        continues another's count.
        """
        if cycles < 0 or seconds < 0:
            msg = f'offsets must be >= 0, got {cycles} cycles and {seconds} s'
            raise ValueError(msg)
        self._cycle_base += int(cycles)
        self._time_base += int(seconds)
        self.analyzer.cycle_offset += int(cycles)
        self.analyzer.time_offset += int(seconds)

    def _rebase(self) -> None:
        """Move whole cycles out of the solver's phase and whole seconds out of its time."""
        solver = self._solver
        cycles = math.floor(float(solver.phase[0]) / TWO_PI + 1e-9)
        seconds = math.floor(float(solver.time[0]))
        if cycles < 1 and seconds < 1:
            return
        cycles, seconds = max(cycles, 0), max(seconds, 0)
        if cycles:
            solver.phase = solver.phase - cycles * TWO_PI
        if seconds:
            solver.time = solver.time - float(seconds)  # exact: t - floor(t) for t >= 1
        self._cycle_base += cycles
        self._time_base += seconds
        self.analyzer.rebase(cycles, seconds)

    @property
    def span_stations(self) -> FloatArray:
        """Span nodes y [m], shape (N,)."""
        return self._solver.grid.y

    @property
    def steps_per_cycle(self) -> int:
        """Internal steps per cycle at the current operating point (at least).

        The automatic count times the refinement :func:`live_steps_per_cycle` found; a sample
        interval shorter than :attr:`nominal_step` steps finer.
        """
        return steps_per_cycle(self._params) * self._refine

    @property
    def refinement(self) -> int:
        """Factor (1, 2, 4 or 8) on the automatic steps per cycle that the step guard needed."""
        return self._refine

    @property
    def nominal_step(self) -> float:
        """Largest internal step [s]: one cycle / :attr:`steps_per_cycle`."""
        return float(self._solver.nominal_step()[0, 0]) / self._refine

    def reset(self) -> None:
        """Back to t = 0 with the initial twist (current parameters kept)."""
        self._solver.reset()
        self.analyzer = CycleAnalyzer(self._params)
        self._completed.clear()
        self._cycle_tip = []
        self._cycle_base = self._time_base = 0

    def sample(self) -> WingSample:
        """Outputs at the current state (does not feed the cycle analyzer)."""
        return self.advance_block(0.0, 1).samples()[0]

    def advance(self, duration: float) -> WingSample:
        """Advance the model by ``duration`` seconds and return the sample at the end.

        The interval is split into the fewest equal substeps not longer than
        :attr:`nominal_step`. Every substep end is fed to the cycle analyzer, so cycle metrics
        do not depend on how often this is called.

        Args:
            duration: Model time to advance [s], >= 0.

        Returns:
            The sample at the new time; ``completed_cycle`` is set when a cycle completed.

        Raises:
            ValueError: Negative or non-finite duration.
            SolverError: The state became non-finite.
        """
        return self.advance_many(duration, 1)[0]

    def advance_many(self, duration: float, count: int) -> list[WingSample]:
        """Advance by ``count`` intervals of ``duration`` seconds in one kernel call.

        Gives the samples that ``count`` calls of :meth:`advance` would give (to rounding), at
        a fraction of the per-sample cost: one compiled run over all substeps and one
        compiled output evaluation (:meth:`advance_block`, as sample objects).

        Args:
            duration: Model time per interval [s], >= 0.
            count: Number of intervals (samples), >= 1.

        Returns:
            The sample at the end of each interval, oldest first; ``completed_cycle`` of a
            sample is the most recent cycle completed in its interval (None if none).

        Raises:
            ValueError: Negative or non-finite duration, or count < 1.
            SolverError: The state became non-finite.
        """
        return self.advance_block(duration, count).samples()

    def advance_block(self, duration: float, count: int, phase_skew: float = 0.0) -> SampleBlock:
        """Advance by ``count`` intervals of ``duration`` seconds; the samples as arrays.

        The same computation as :meth:`advance_many` without one Python object per sample:
        a publisher that serialises the arrays directly (the simulator node) pays the model
        cost only. Completed cycles are also queued for :meth:`pop_cycles`.

        Args:
            duration: Model time per interval [s], >= 0.
            count: Number of intervals (samples), >= 1.
            phase_skew: Extra flap phase per interval [rad] (0: none): the phase advances by
                2 pi f duration + phase_skew per sample while the flap rates keep f, e.g. to
                pull the model toward a measured phase smoothly (:meth:`set_phase` jumps).

        Returns:
            The block of ``count`` samples, oldest first.

        Raises:
            ValueError: Negative or non-finite duration, or count < 1.
            SolverError: The state became non-finite.
        """
        if not (duration >= 0.0 and math.isfinite(duration)):
            msg = f'duration must be finite and >= 0 s, got {duration!r}'
            raise ValueError(msg)
        if count < 1:
            msg = f'count must be >= 1 sample, got {count!r}'
            raise ValueError(msg)
        if not math.isfinite(phase_skew):
            msg = f'phase_skew must be finite, got {phase_skew!r}'
            raise ValueError(msg)
        solver = self._solver
        if duration == 0.0:
            outs = solver.sample()
            rows = np.zeros(count, dtype=np.intp)
            return self._block(outs, rows, (), ())
        per = max(1, math.ceil(duration / self.nominal_step - 1e-9))
        steps = per * count
        h = np.full((1, 1), duration / per)
        record = self._records.get(steps)
        if record is None:
            record = StateRecord(steps, 1, solver.modes)
            self._records = {steps: record}
        record.clear()
        solver.advance(steps, h, record, phase_skew / per)
        if not solver.finite()[0]:
            msg = f'model state diverged at t = {self.time:.6g} s'
            raise SolverError(msg)
        end_state, end_force = solver.current_state()
        if steps == 1:
            state, force = end_state[None], end_force[None]
            phase, time = solver.phase[None], solver.time[None]
        else:
            state = np.concatenate([record.state[1:steps], end_state[None]], axis=0)
            force = np.concatenate([record.force[1:steps], end_force[None]], axis=0)
            phase = np.concatenate([record.phase[1:steps], solver.phase[None]], axis=0)
            time = np.concatenate([record.time[1:steps], solver.time[None]], axis=0)
        outs = solver.outputs(state, force, phase, time, with_aoa=True)
        tip = outs.twist[:, 0, -1]
        mid = outs.twist[:, 0, :] @ self._mid_row
        loads = outs.loads
        columns = (time[:, 0], phase[:, 0], outs.flap_angle[:, 0], loads.thrust[:, 0],
                   loads.thrust_inertial[:, 0], loads.lift[:, 0], loads.power[:, 0],
                   loads.hinge_moment[:, 0], tip, mid)  # fmt: skip
        closed = self.analyzer.add_many(*columns)
        cycles = [metrics for _row, metrics in closed]
        cycle_rows = [row // per for row, _metrics in closed]  # the sample holding the end
        self._completed.extend(cycles)
        self._check_cycles(tip, [row for row, _metrics in closed])
        block = self._block(outs, np.arange(per - 1, steps, per), tuple(cycles), tuple(cycle_rows))
        self._rebase()
        return block

    def _check_cycles(self, tip: FloatArray, ends: list[int]) -> None:
        """The live step check: refine after a cycle with step-scale tip-twist content.

        ``tip`` holds the tip twist [rad] at every internal step of the block just run,
        ``ends`` the rows that closed a cycle (the first sample of the next one). Each closed
        cycle's samples at the internal step (this block's and those kept from earlier ones)
        give :func:`~flapwing_sim.core.stepguard.high_band_fraction`; above
        :data:`~flapwing_sim.core.stepguard.FINAL_FRACTION` the refinement doubles (at most
        ``2 ** MAX_REFINE``), taking effect at the next call.
        """
        start = 0
        for end in ends:
            samples = np.concatenate([*self._cycle_tip, tip[start:end]])
            self._cycle_tip = []
            start = end
            if samples.size < 8:
                continue
            fraction = float(high_band_fraction(samples[:, None])[0])
            self.last_high_band_fraction = fraction
            if fraction > FINAL_FRACTION and self._refine < 1 << MAX_REFINE:
                self._refine *= 2
                self.live_refinements += 1
        self._cycle_tip.append(tip[start:].copy())
        if sum(a.size for a in self._cycle_tip) > _MAX_CYCLE_SAMPLES:
            self._cycle_tip = [self._cycle_tip[-1][-_MAX_CYCLE_SAMPLES:]]

    def _block(
        self,
        outs: SolverOutputs,
        rows: NDArray[np.intp],
        cycles: tuple[CycleMetrics, ...],
        cycle_rows: tuple[int, ...],
    ) -> SampleBlock:
        """The sample rows ``rows`` (indices into the substep axis) of ``outs`` as a block."""
        stepped = outs.time.ndim == 2  # (substeps, cases, ...) or one state (cases, ...)

        def pick(values: FloatArray) -> FloatArray:
            return np.ascontiguousarray((values if stepped else values[None])[rows, 0])

        twist = pick(outs.twist)
        theta = pick(outs.phase)
        loads = outs.loads
        return SampleBlock(
            time=pick(outs.time) + self._time_base,
            phase=theta % TWO_PI,
            cycle_index=np.floor(theta / TWO_PI + 1e-9).astype(np.int64) + self._cycle_base,
            frequency=self._params.kinematics.frequency,
            flap_angle=pick(outs.flap_angle),
            flap_rate=pick(outs.flap_rate),
            flap_acceleration=pick(outs.flap_acceleration),
            span_stations=self._solver.grid.y,
            twist=twist,
            twist_rate=pick(outs.twist_rate),
            angle_of_attack=pick(outs.angle_of_attack),
            thrust=pick(loads.thrust),
            thrust_inertial=pick(loads.thrust_inertial),
            lift=pick(loads.lift),
            hinge_moment=pick(loads.hinge_moment),
            power=pick(loads.power),
            mid_twist=twist @ self._mid_row,
            cycles=cycles,
            cycle_rows=cycle_rows,
        )

    def pop_cycles(self) -> list[CycleMetrics]:
        """All cycle metrics completed since the last call (oldest first)."""
        done, self._completed = self._completed, []
        return done

    def set_operating_point(
        self,
        *,
        frequency: float | None = None,
        forward_speed: float | None = None,
        torsional_stiffness: float | None = None,
        descent_speed: float | None = None,
        air_density: float | None = None,
        probe_step: bool = True,
    ) -> ModelParams:
        """Change the operating point while running, continuously.

        The state (twist field and flap phase) is kept, so the flap angle does not jump; the
        settle test of the cycle analyzer restarts and reports when the new state has settled.
        The step is probed at the new point first (:func:`live_steps_per_cycle`), unless only
        the frequency changes and ``probe_step`` is false (a followed frequency: the live
        cycle check of the module docstring then guards the step).

        Args:
            frequency: f [Hz].
            forward_speed: U [m/s].
            torsional_stiffness: GJ [N m^2].
            descent_speed: w [m/s].
            air_density: rho_air [kg/m^3].
            probe_step: Probe the step when only f changes.

        Returns:
            The new parameters.

        Raises:
            ParameterError: An invalid value (nothing changes then).
            SolverError: No trustworthy step at the new point (nothing changes then).
        """
        given = (frequency, forward_speed, torsional_stiffness, descent_speed, air_density)
        new, refine = self._prepare(given, probe_step)
        if new is self._params:
            return new
        self._refine = refine
        self._solver.set_cases([new])
        self._params = new
        self.analyzer.update_params(new)
        return new

    def check_operating_point(
        self,
        *,
        frequency: float | None = None,
        forward_speed: float | None = None,
        torsional_stiffness: float | None = None,
        descent_speed: float | None = None,
        air_density: float | None = None,
    ) -> ModelParams:
        """The parameters :meth:`set_operating_point` would move to, without moving.

        Validates the values and probes the step there (cached, so the following
        :meth:`set_operating_point` does not run it again).

        Raises:
            ParameterError: An invalid value.
            SolverError: No trustworthy step at the new point.
        """
        given = (frequency, forward_speed, torsional_stiffness, descent_speed, air_density)
        return self._prepare(given, True)[0]

    def _prepare(
        self, given: tuple[float | None, ...], probe_step: bool
    ) -> tuple[ModelParams, int]:
        """(new parameters, their refinement) for the values of :data:`LIVE_KEYS`, in order."""
        changes = {
            key: v for key, v in zip(LIVE_KEYS.values(), given, strict=True) if v is not None
        }
        if not changes:
            return self._params, self._refine
        new = self._params.with_values(changes)
        only_f = all(
            new.get(k) == self._params.get(k) for k in LIVE_KEYS.values() if k != _FREQUENCY
        )
        if only_f and not probe_step:
            return new, self._refine
        return new, live_steps_per_cycle(new) // steps_per_cycle(new)

    def set_phase(self, phase: float) -> None:
        """Jump to a flap phase (e.g. the measured rig phase), keeping the twist state.

        The phase is taken modulo 2 pi and the nearest unwrapped value is used, so the cycle
        count continues.

        Args:
            phase: Flap phase [rad] (any real value).
        """
        current = float(self._solver.phase[0])
        delta = (float(phase) - current + math.pi) % TWO_PI - math.pi
        self._solver.set_phase(np.asarray([current + delta]))
