"""
The encoder's index mark: where it is on the scale and its latch.

ROS-free. An incremental encoder counts from wherever the slide was at power-up; the index
mark latches the counter at one known place on the scale, which homing
(:mod:`piezoworm_ros.core.axis.homing`) uses as the reference for the axis' zero. The device
emulator and the simulated backend both model the mark with :class:`IndexMark`.
"""

from __future__ import annotations

from piezoworm_ros.core.errors import finite_float, ParameterError

#: Default position of the index mark on the emulated and simulated scale (m).
DEFAULT_INDEX_POSITION = 1e-3


class IndexMark:
    """
    An encoder index mark at ``position`` (m) that latches once per arming.

    The latched count is the count of the mark's position, as an index pulse latches the
    counter where it fires.

    Parameters
    ----------
    position : float
        Where the mark is on the scale, m (in the encoder's power-up frame).
    resolution : float
        Encoder resolution, m: the latched value is the count of the mark's position.

    """

    def __init__(self, position: float = DEFAULT_INDEX_POSITION,
                 resolution: float = 10e-9) -> None:
        self.position = finite_float('index position', position)
        self.resolution = finite_float('encoder resolution', resolution)
        if self.resolution <= 0.0:
            raise ParameterError(f'encoder resolution must be > 0, got {resolution!r}')
        self.count = round(self.position / self.resolution)
        self.latched = False

    def rearm(self) -> None:
        """Forget the latch (ARM, or the start of a homing search)."""
        self.latched = False

    def update(self, previous_position: float, position: float) -> bool:
        """
        Latch if the slide went over the mark from ``previous_position`` to ``position``.

        Returns True when this call latched it (the first crossing since :meth:`rearm`).
        """
        if self.latched:
            return False
        low, high = min(previous_position, position), max(previous_position, position)
        if low <= self.position <= high and low != high:
            self.latched = True
            return True
        return False
