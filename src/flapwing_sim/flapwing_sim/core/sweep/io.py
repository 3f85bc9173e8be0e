"""Sweep tables on disk: CSV, compressed npz with the grid, and the definitions to quote."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from flapwing_sim.core.groups import GROUP_DEFINITIONS
from flapwing_sim.core.sweep.grid import MAPPING_DEFINITIONS
from flapwing_sim.core.sweep.runner import SweepResult

FloatArray = NDArray[np.float64]
Table = dict[str, NDArray[Any]]


# ----------------------------------------------------------------------------------- I/O
def write_table_csv(table: Mapping[str, NDArray[Any]], path: str | Path) -> None:
    """Write a tidy table as CSV (header = column names; floats with repr precision).

    Args:
        table: ``{column: (rows,)}``.
        path: Output file.
    """
    names = list(table)
    rows = len(next(iter(table.values()))) if names else 0
    with Path(path).open('w', newline='', encoding='utf-8') as fh:
        writer = csv.writer(fh)
        writer.writerow(names)
        cols = [table[n].tolist() for n in names]
        for r in range(rows):
            writer.writerow([_csv_cell(col[r]) for col in cols])


def _csv_cell(value: object) -> object:
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, float) and not math.isfinite(value):
        return 'nan' if math.isnan(value) else ('inf' if value > 0 else '-inf')
    return value


def save_table_npz(result: SweepResult, path: str | Path) -> None:
    """Save the table (one array per column) plus ``__grid__`` (JSON of the grid)."""
    columns = cast(dict[str, Any], result.table)
    np.savez_compressed(path, __grid__=np.asarray(json.dumps(result.grid.describe())), **columns)


def load_table_npz(path: str | Path) -> tuple[Table, dict[str, Any]]:
    """Load a table written by :func:`save_table_npz`.

    Returns:
        ``(table, grid description)``.
    """
    with np.load(path, allow_pickle=False) as data:
        table = {name: data[name] for name in data.files if name != '__grid__'}
        grid = json.loads(str(data['__grid__'])) if '__grid__' in data.files else {}
    return table, grid


def definitions() -> dict[str, str]:
    """All definitions an output should quote: the groups and the axis mappings."""
    return {**GROUP_DEFINITIONS, **{f'axis {k}': v for k, v in MAPPING_DEFINITIONS.items()}}
