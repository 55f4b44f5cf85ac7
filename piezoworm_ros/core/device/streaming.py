"""
The streaming mode's vocabulary on the host: setpoint blocks out, sample batches in.

ROS-free. With ``device.control: device`` the device closes the fast loop itself and the host
streams the reference ahead of it (docs/device_protocol.md, section 9). This module holds what
both ends of the host's side share: :class:`SetpointBlock` and :class:`DeviceBatch` as the
host's code sees them (numpy arrays, names for the states), the loop settings
(:class:`StreamSettings`) and the :class:`StreamTransport` protocol that the device link
(:class:`~piezoworm_ros.core.device.link.DeviceStream`) and test doubles implement. The host's
handle on the device's loop is :class:`~piezoworm_ros.core.axis.device_loop.StreamingLoop`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math
from typing import Any, Protocol

import numpy as np
from piezoworm_ros.core.device.protocol import BATCH_TICKS
from piezoworm_ros.core.model.params import AxisParameters

#: Stream states a device reports in its batches.
IDLE, STREAMING, UNDERRUN, LINK_HOLD, SAFE, HOMING = (
    'idle', 'streaming', 'underrun', 'link_hold', 'safe', 'homing')
#: What each stream state that ends the stream means, for the fault the host latches.
STREAM_FAULTS = {
    UNDERRUN: 'device: the setpoint stream ran dry (underrun); the device ramped to a stop '
              'and holds under closed loop; reset the fault to go on',
    LINK_HOLD: 'device: no frame from the host within its link_timeout (link hold); the '
               'device ramped to a stop and holds under closed loop; reset the fault',
    SAFE: 'device: held without the host for its hold_timeout (safe state): clamp 0 V, '
          'fault latched; reset the fault, then home if required',
}
REBOOTED = 'device rebooted: the axis must be homed again'


@dataclass(frozen=True)
class SetpointBlock:
    """Setpoints for consecutive device ticks from ``first_tick`` on (m)."""

    seq: int
    first_tick: int
    positions: np.ndarray
    replace: bool = False      # the device drops what it holds from first_tick on
    end: bool = False          # the stream ends here: hold after it, no underrun

    def truncated(self, before_tick: int) -> 'SetpointBlock':
        """Return the block without its ticks from ``before_tick`` on."""
        return replace(self, positions=self.positions[:max(0, before_tick - self.first_tick)])


@dataclass(frozen=True)
class DeviceBatch:
    """
    One sample batch from the device: every tick from ``first_tick`` on, and its stream.

    Per-tick arrays: ``position``, ``setpoint`` (m), ``extender_signal``, ``clamp_signal``
    (V), ``engaged_clamp`` and ``mode`` (``AxisState`` values, uint8). Then the stream:
    ``state`` (one of the stream states), ``fault`` (the device's reason, '' if none),
    ``buffer_end_tick`` (the last tick with a setpoint), ``last_block_seq`` (the newest
    block applied, cumulative), ``homed`` and the homing run's ``homing_phase`` (''
    none, or a phase of :class:`~piezoworm_ros.core.axis.homing.HomingStatus`) with its
    ``index_position`` (m), the device's block counters, its lateness and how far its tick
    clock slipped since power-up (s; both 0 on a hardware device).
    """

    seq: int
    first_tick: int
    position: np.ndarray
    setpoint: np.ndarray
    extender_signal: np.ndarray
    clamp_signal: np.ndarray
    engaged_clamp: np.ndarray
    mode: np.ndarray
    state: str = IDLE
    fault: str = ''
    buffer_end_tick: int = -1
    last_block_seq: int = 0
    homing_id: int = 0
    switch_count: int = -1        # clamp switches after the batch (-1: counted by the host)
    refused_blocks: int = 0
    homed: bool = False
    homing_phase: str = ''
    index_position: float = math.nan
    late_blocks: int = 0
    duplicate_blocks: int = 0
    foreign_blocks: int = 0
    underruns: int = 0
    lateness: float = 0.0
    clock_slip: float = 0.0

    @property
    def last_tick(self) -> int:
        """Return the tick of the batch's last sample."""
        return self.first_tick + len(self.position) - 1


def follows(batch: DeviceBatch, before: DeviceBatch) -> bool:
    """Whether ``batch`` is the one right after ``before``: the next sequence number and tick."""
    return (batch.seq == ((before.seq + 1) & 0xFFFFFFFF)
            and batch.first_tick == before.last_tick + 1)


def merged(batches: list[DeviceBatch]) -> DeviceBatch:
    """
    Return consecutive batches (each :func:`follows` the one before) as one.

    Every tick of them in order; the stream's fields (state, counters, lateness, ...) are
    the last one's, as they are after its last tick.
    """
    if len(batches) == 1:
        return batches[0]
    last = batches[-1]
    return replace(last, first_tick=batches[0].first_tick, **{
        name: np.concatenate([getattr(b, name) for b in batches])
        for name in ('position', 'setpoint', 'extender_signal', 'clamp_signal',
                     'engaged_clamp', 'mode')})


@dataclass(frozen=True)
class StreamSettings:
    """What the host configures the device's loop with (sent before the stream starts)."""

    axis_parameters: AxisParameters
    limits: Any                   # LoopLimits
    batch_ticks: int = BATCH_TICKS
    link_timeout: float = 0.05
    hold_timeout: float = 1.0
    require_homing: bool = False


class StreamTransport(Protocol):
    """The device's side of the stream as the host sees it (the device link, or a fake)."""

    def open(self) -> Any:  # noqa: A003 (as a socket's)
        """Open the session (handshake); the channel stays disarmed."""

    def start_stream(self, settings: StreamSettings) -> None:
        """Configure the device's loop and arm it; it holds where the axis is."""

    def configure_stream(self, settings: StreamSettings) -> None:
        """Send new loop settings while streaming (refused with the reason)."""

    def stop_stream(self) -> None:
        """Disarm: the device goes to its safe state (clamp 0 V)."""

    def send_block(self, block: SetpointBlock) -> None:
        """Send a setpoint block (fire and forget; the batches acknowledge it)."""

    def command(self, name: str, *args: Any) -> int:
        """Run the device command ``name`` (stop, enable, disable, home, resume); its value."""

    def receive(self, timeout: float) -> list[DeviceBatch]:
        """Return the batches that arrived, waiting up to ``timeout`` s for the first."""

    def keepalive(self) -> None:
        """Tell the device the host is there while no block is due."""

    def recover(self) -> str:
        """Reconnect if need be, clear the device's fault, re-arm; '' or a notice."""

    def probe_rebooted(self) -> bool | None:
        """Ask who the device is: True if it rebooted since the session opened (None: silent)."""

    def diagnostics(self) -> dict[str, str]:
        """Return the link's own figures."""

    def close(self) -> None:
        """End the session (nothing moves after it)."""
