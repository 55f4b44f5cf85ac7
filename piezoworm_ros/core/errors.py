"""Domain errors of the piezoworm core.

Each error carries a precise message; the ROS nodes pass the message on unchanged (an
aborted goal, a refused parameter, a failed service response).
"""


class PiezowormError(Exception):
    """Base class of every error the core raises on purpose."""


class ParameterError(PiezowormError, ValueError):
    """A parameter is out of range, not finite, or inconsistent with another one."""


class BackendError(PiezowormError, RuntimeError):
    """A backend cannot do what was asked (not configured, not active, I/O failure)."""
