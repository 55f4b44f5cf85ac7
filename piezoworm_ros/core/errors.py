"""
Domain errors of the piezoworm core.

Each error carries a precise message; the ROS nodes pass the message on unchanged (an
aborted goal, a refused parameter, a failed service response).
"""

import math


class PiezowormError(Exception):
    """Base class of every error the core raises on purpose."""


class ParameterError(PiezowormError, ValueError):
    """A parameter is out of range, not finite, or inconsistent with another one."""


class BackendError(PiezowormError, RuntimeError):
    """A backend cannot do what was asked (not configured, not active, I/O failure)."""


def finite_float(name: str, value: object,
                 error: type[PiezowormError] = ParameterError) -> float:
    """
    ``value`` as a finite float, or ``error`` naming ``name`` (a bool is not a number).

    Parameters
    ----------
    name : str
        What the value is, for the message.
    value : object
        The value to check.
    error : type
        The :class:`PiezowormError` subclass to raise.

    """
    if isinstance(value, bool):
        raise error(f'{name} must be a number, got {value!r}')
    try:
        result = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise error(f'{name} must be a number, got {value!r}') from None
    if not math.isfinite(result):
        raise error(f'{name} must be finite, got {result!r}')
    return result
