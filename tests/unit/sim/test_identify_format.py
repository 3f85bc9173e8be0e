"""Numbers are printed with the digits their standard error supports (issue 27: no ± 0.000)."""

from __future__ import annotations

import math

from flapwing_sim.core.identify import format_interval, format_value


def test_two_significant_digits_of_the_error_and_the_value_to_match() -> None:
    assert format_value(2.749672, 0.000264) == '2.74967 ± 0.00026'
    assert format_value(0.0016, 0.00004) == '0.001600 ± 0.000040'
    assert format_value(4.80028, 0.00148, 'W') == '4.8003 ± 0.0015 W'
    assert format_value(120.011, 0.0411, 'Hz') == '120.011 ± 0.041 Hz'
    # Tiny and huge numbers share one exponent; the error keeps its two digits.
    assert format_value(-1.2e-5, 3.4e-10) == '(-1.200000 ± 0.000034)e-5'
    assert format_value(1234567.0, 12.0) == '(1.234567 ± 0.000012)e6'
    # No error: the value alone, never "± 0.000" or "± nan".
    assert format_value(0.5, math.nan) == '0.5'
    assert format_value(0.5, math.inf) == '0.5'
    assert format_value(None, 0.1) == 'n/a'
    for v, s in ((1e-4, 3e-7), (0.05, 4e-7), (2.75, 2e-4), (0.3, 1.7e-5)):
        assert '± 0.000 ' not in format_value(v, s) + ' '
        assert not format_value(v, s).endswith('± 0.000')


def test_interval_at_the_values_precision() -> None:
    text, lo, hi = format_interval(2.75004, 0.000207)
    assert text == '[2.74963, 2.75045]'
    assert lo < 2.75 < hi
    assert format_interval(1.0, math.nan)[0] == 'n/a'
