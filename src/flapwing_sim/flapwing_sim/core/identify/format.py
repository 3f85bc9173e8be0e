"""Numbers with the precision their standard error supports (no ``± 0.000``).

stdlib only.
"""

from __future__ import annotations

import math

__all__ = ['decimals_for', 'format_interval', 'format_value']


def decimals_for(stderr: float, digits: int = 2) -> int | None:
    """Decimal places that show ``digits`` significant digits of ``stderr`` (None: unknown)."""
    if not (math.isfinite(stderr) and stderr > 0):
        return None
    return max(0, digits - 1 - math.floor(math.log10(stderr)))


def _fixed(x: float, places: int) -> str:
    return f'{x:.{places}f}'


def _scaled(value: float, se: float, unit: str) -> str:
    """``(v ± s)eN`` with ``N`` the larger of the value's and the error's exponents."""
    exp = math.floor(math.log10(max(abs(value), se)))
    scale = 10.0**exp
    places = decimals_for(se / scale) or 0
    return f'({value / scale:.{places}f} ± {se / scale:.{places}f})e{exp}{unit}'


def format_value(value: float | None, stderr: float | None, unit: str = '') -> str:
    """``value ± stderr`` with two significant digits of the error, the value to match.

    >>> format_value(2.749672, 0.000264)
    '2.74967 ± 0.00026'
    >>> format_value(0.0016, float('nan'))
    '0.0016'
    """
    u = f' {unit}' if unit and unit != '-' else ''
    if value is None or not math.isfinite(value):
        return 'n/a'
    se = float('nan') if stderr is None else float(stderr)
    places = decimals_for(se)
    if places is None:
        return f'{value:.4g}{u}'
    if places > 8 or max(abs(value), se) >= 1e6:  # one exponent for both
        return _scaled(value, se, u)
    return f'{_fixed(value, places)} ± {_fixed(se, places)}{u}'


def format_interval(value: float, stderr: float, z: float = 1.96) -> tuple[str, float, float]:
    """The ``value ± z stderr`` interval as text (the value's precision) and its ends."""
    lo, hi = value - z * stderr, value + z * stderr
    places = decimals_for(stderr)
    if places is None:
        return 'n/a', math.nan, math.nan
    if places > 8 or max(abs(lo), abs(hi)) >= 1e6:
        return f'[{lo:.4g}, {hi:.4g}]', lo, hi
    return f'[{_fixed(lo, places)}, {_fixed(hi, places)}]', lo, hi
