"""Deprecated alias: :func:`table_from_core` lives in :mod:`flapwing_rig.devices.load_model`.

Kept for one release; importing this module warns. The table is now made by the model core's
settled-cycle service (``flapwing_sim.core.tables.load_table`` on ``run_batch``), with its
settle test and step guard, instead of a settle loop of its own.
"""

from __future__ import annotations

import warnings

from flapwing_rig.devices.load_model import DEFAULT_FREQUENCIES_HZ, table_from_core

__all__ = ['DEFAULT_FREQUENCIES_HZ', 'table_from_core']

warnings.warn(
    'flapwing_rig.devices.core_loads is deprecated: import table_from_core from '
    'flapwing_rig.devices.load_model',
    DeprecationWarning,
    stacklevel=2,
)
