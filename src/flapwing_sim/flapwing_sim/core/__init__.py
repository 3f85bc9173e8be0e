"""ROS-free aeroelastic model of a flexible flapping wing (Pourtakdoust & Aliabadi 2012).

numpy/scipy/stdlib, plus numba for the compiled stepping kernel (:mod:`.kernel`, cached on
disk). The model is docs/model.md; this package implements it:

* Parameters -- :data:`PARAM_SPECS` (one table: keys, types, defaults, units, ranges, used for
  validation, YAML and the ROS parameter declarations), :class:`ModelParams`,
  :func:`load_params`.
* Live stepping -- :class:`WingSimulation` (``advance``, ``set_operating_point``,
  ``set_phase``) producing :class:`WingSample` and, per completed cycle, :class:`CycleMetrics`,
  at the step :func:`live_steps_per_cycle` takes from the runs' step guard.
* Runs -- :func:`run` (one case, series + per-cycle metrics, :class:`RunResult`) and
  :func:`run_batch` (many cases vectorised, :class:`CaseResult`), same solver.
* Streaming metrics -- :class:`CycleAnalyzer`; dimensionless groups -- :data:`GROUP_DEFINITIONS`.
* Rig support -- :func:`load_table` (settled loads over flap phase and frequency).
* Reference -- :func:`solve_mol` (method of lines + scipy solve_ivp, the benchmark baseline).

Loads are vehicle totals (both wings), SI units, signs as in docs/model.md.
"""

from __future__ import annotations

from flapwing_sim.core.groups import GROUP_DEFINITIONS, GroupValues, dimensionless_groups
from flapwing_sim.core.live import SampleBlock, WingSample, WingSimulation, live_steps_per_cycle
from flapwing_sim.core.loads import WINGS
from flapwing_sim.core.metrics import HARMONICS, CycleAnalyzer, CycleMetrics
from flapwing_sim.core.params import (
    PARAM_SPECS,
    SPECS_BY_KEY,
    AeroParams,
    FlightParams,
    KinematicsParams,
    ModelParams,
    NumericsParams,
    ParamSpec,
    VehicleParams,
    find_config,
    load_params,
    parse_override,
)
from flapwing_sim.core.reference import MolResult, solve_mol
from flapwing_sim.core.simulation import (
    CaseResult,
    CycleWaveform,
    RunResult,
    run,
    run_batch,
)
from flapwing_sim.core.solver import TorsionSolver, cycle_period, steps_per_cycle
from flapwing_sim.core.tables import LoadTable, TableLoads, load_table
from flapwing_sim.errors import ParameterError, SolverError

__all__ = [
    'GROUP_DEFINITIONS',
    'HARMONICS',
    'PARAM_SPECS',
    'SPECS_BY_KEY',
    'WINGS',
    'AeroParams',
    'CaseResult',
    'CycleAnalyzer',
    'CycleMetrics',
    'CycleWaveform',
    'FlightParams',
    'GroupValues',
    'KinematicsParams',
    'LoadTable',
    'ModelParams',
    'MolResult',
    'NumericsParams',
    'ParamSpec',
    'ParameterError',
    'RunResult',
    'SampleBlock',
    'SolverError',
    'TableLoads',
    'TorsionSolver',
    'VehicleParams',
    'WingSample',
    'WingSimulation',
    'cycle_period',
    'dimensionless_groups',
    'find_config',
    'live_steps_per_cycle',
    'load_params',
    'load_table',
    'parse_override',
    'run',
    'run_batch',
    'solve_mol',
    'steps_per_cycle',
]
