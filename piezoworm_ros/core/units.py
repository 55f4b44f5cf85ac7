"""
Lengths and speeds typed by a person (``1mm``, ``500um``, ``20 nm``, ``1e-3``) to SI, and back.

A bare number is SI (m, or m/s for a speed). A unit may follow, with or without a space:
``m``, ``mm``, ``um`` (also ``µm``, ``μm``), ``nm``; a speed may add ``/s``. Anything else
(an unknown unit, an empty string, a non-finite number) is refused with a
:class:`UnitError` that names the text and what is expected. :func:`format_length` writes
a length for a person (``0.001`` -> ``'1 mm'``).
"""

from __future__ import annotations

import math
import re

from piezoworm_ros.core.errors import PiezowormError

__all__ = ['LENGTH_UNITS', 'UnitError', 'format_length', 'parse_length', 'parse_speed']

#: metres per unit
LENGTH_UNITS = {'m': 1.0, 'mm': 1e-3, 'um': 1e-6, 'µm': 1e-6, 'μm': 1e-6, 'nm': 1e-9}

_QUANTITY = re.compile(r'^\s*(?P<number>[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*'
                       r'(?P<unit>[a-zA-Zµμ]*)(?P<per>\s*/\s*s)?\s*$')


class UnitError(PiezowormError, ValueError):
    """A length or speed that cannot be read."""


def _parse(text: str, what: str, per_second: bool) -> float:
    expected = ', '.join(u for u in LENGTH_UNITS if u not in ('µm', 'μm'))
    suffix = '/s' if per_second else ''
    if not isinstance(text, str):
        raise UnitError(f'{what} must be text, got {text!r}')
    match = _QUANTITY.match(text)
    if match is None or (match['per'] and not per_second):
        raise UnitError(f'bad {what} {text!r}: expected a number with an optional unit '
                        f'({expected}{", with /s" if per_second else ""}), e.g. 1{"mm" + suffix}')
    unit = match['unit'] or 'm'
    if unit not in LENGTH_UNITS:
        raise UnitError(f'bad {what} {text!r}: unknown unit {unit!r} (use {expected})')
    value = float(match['number']) * LENGTH_UNITS[unit]
    if not math.isfinite(value):
        raise UnitError(f'bad {what} {text!r}: not a finite number')
    return value


def parse_length(text: str) -> float:
    """Parse a length in m from ``text`` (``'1mm'`` -> 0.001, ``'20 nm'`` -> 2e-8, ``'1e-3'``)."""
    return _parse(text, 'length', per_second=False)


def parse_speed(text: str) -> float:
    """Parse a speed in m/s from ``text`` (``'1mm/s'`` or ``'1mm'`` -> 0.001, ``'1e-4'``)."""
    return _parse(text, 'speed', per_second=True)


def format_length(value: float) -> str:
    """Format a length in m as text in mm, um or nm with three significant digits."""
    if not math.isfinite(value):
        return str(value)
    magnitude = abs(value)
    if magnitude >= 1e-3:
        return f'{value * 1e3:.3g} mm'
    if magnitude >= 1e-6:
        return f'{value * 1e6:.3g} um'
    return f'{value * 1e9:.3g} nm'
