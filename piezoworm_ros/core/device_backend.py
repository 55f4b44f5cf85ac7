"""``backend: device``: one axis on a channel of the stage's I/O device (ROS-free).

:class:`DeviceBackend` is an :class:`~piezoworm_ros.core.backend.AxisBackend` over a
:class:`~piezoworm_ros.core.device_link.DeviceLink`. It is *clocked*: ``read`` blocks until
the device's SAMPLE of the next tick arrives (the device is the clock), ``write`` answers it
with the COMMAND for that tick. Lifecycle: ``configure`` handshakes (version and layout
checked) and sends CONFIG; ``activate`` clears the device's latched fault and arms;
``deactivate`` disarms (the device goes to its safe state: clamp 0 V); ``clear_error``
reconnects with a new session, configures, clears and arms again, so that the loop can
hold where the axis is; it never moves by itself.

Positions are ``encoder_count / counts_per_metre - zero``; :meth:`DeviceBackend.set_zero`
sets ``zero`` after homing. A device that rebooted (another ``boot_id`` at the reconnect)
has lost its count: the backend is then no longer homed and :attr:`notice` says so.
"""

from __future__ import annotations

import math
import time

from piezoworm_ros.core.backend import AxisBackend, BackendStatus
from piezoworm_ros.core.device_link import (ChannelConfig, DeviceLink, DeviceLinkError,
                                            LatchedSample)
from piezoworm_ros.core.errors import BackendError, ParameterError
from piezoworm_ros.core.params import AxisParameters

#: While the channel is not streaming, ``read`` waits this long before it raises, so that a
#: clocked loop in fault does not spin.
IDLE_READ_PAUSE = 2e-3


class DeviceBackend(AxisBackend):
    """One channel of the I/O device as an axis backend.

    Parameters
    ----------
    host, port : str, int
        The device's address (``device.host``, ``device.port``).
    channel : str
        The channel's name on the device (``device.channel``).
    watchdog_timeout : float
        s, the device's watchdog for this channel (``device.watchdog_timeout``).
    connect_timeout : float
        s to wait for the handshake and each request (``device.connect_timeout``).
    sample_timeout : float
        s without a SAMPLE after which the link counts as lost (``device.sample_timeout``).
    """

    clocked = True

    def __init__(self, host: str = '127.0.0.1', port: int = 47000, channel: str = 'x',
                 watchdog_timeout: float = 2e-3, connect_timeout: float = 1.0,
                 sample_timeout: float = 0.02) -> None:
        super().__init__()
        for name, value, low, high in (('watchdog_timeout', watchdog_timeout, 1e-4, 1.0),
                                       ('connect_timeout', connect_timeout, 1e-3, 60.0),
                                       ('sample_timeout', sample_timeout, 1e-3, 10.0)):
            if not (isinstance(value, (int, float)) and math.isfinite(value)
                    and low <= value <= high):
                raise ParameterError(f'device.{name} must be in [{low:g}, {high:g}] s, '
                                     f'got {value!r}')
        if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
            raise ParameterError(f'device.port must be an integer in [1, 65535], got {port!r}')
        self.watchdog_timeout = float(watchdog_timeout)
        self.link = DeviceLink(host, port, channel, connect_timeout, sample_timeout)
        self.zero = 0.0
        self.homed = False
        self.notice = ''
        self._counts_per_metre = 1.0
        self._sample: LatchedSample | None = None

    # -- lifecycle hooks -------------------------------------------------------------
    def _on_configure(self, params: AxisParameters) -> None:
        info = self._connect(params)
        resolution = 1.0 / info.counts_per_metre
        if not math.isclose(resolution, params.encoder.resolution, rel_tol=1e-6):
            self.link.close()
            raise BackendError(
                f'the device counts {info.counts_per_metre:g} counts/m '
                f'({resolution:g} m per count) but encoder.resolution is '
                f'{params.encoder.resolution:g} m; set encoder.resolution to match')

    def _connect(self, params: AxisParameters):
        try:
            info = self.link.open()
        except DeviceLinkError as exc:
            raise BackendError(str(exc)) from None
        if not math.isclose(info.sample_rate, params.sample_rate, rel_tol=1e-9):
            self.link.close()
            raise BackendError(f'the device samples at {info.sample_rate:g} Hz but '
                               f'sample_rate_hz is {params.sample_rate:g} Hz; set '
                               f'sample_rate_hz to {info.sample_rate:g}')
        sup = params.supervisor
        try:
            self.link.configure(ChannelConfig(
                watchdog_timeout=self.watchdog_timeout, extender_min=sup.signal_min,
                extender_max=sup.signal_max, clamp_min=sup.signal_min,
                clamp_max=sup.signal_max, extender_safe=sup.initial_extender_signal))
        except DeviceLinkError as exc:
            self.link.close()
            raise BackendError(str(exc)) from None
        self._counts_per_metre = info.counts_per_metre
        if self.link.rebooted:
            self.homed = False
            self.zero = 0.0
            self.notice = 'device rebooted: the axis must be homed again'
        return info

    def _on_activate(self) -> None:
        try:
            self.link.clear_fault()
            self.link.arm()
        except DeviceLinkError as exc:
            raise BackendError(str(exc)) from None
        self._status = BackendStatus()

    def _on_deactivate(self) -> None:
        # the device's safe state: clamp 0 V, extender held
        if self.link.connected:
            try:
                self.link.disarm(timeout=0.2)
            except DeviceLinkError:
                pass      # the watchdog gets there within watchdog_timeout anyway

    def _on_clear_error(self) -> None:
        """Reconnect (a new session, re-handshake), configure, clear and arm; then hold."""
        if self._status.ok and self.link.armed:
            return
        try:
            self._connect(self.params)
            if self._lifecycle == 'active':
                self._on_activate()
            self._status = BackendStatus()
        except BackendError as exc:
            self._status = BackendStatus.error(str(exc))

    # -- I/O -------------------------------------------------------------------------
    def _read(self, t: float) -> float:
        link = self.link
        if not link.armed:
            time.sleep(IDLE_READ_PAUSE)
            raise BackendError(self._status.reason or 'device channel not armed')
        try:
            sample = link.read_sample()
        except DeviceLinkError as exc:
            self._status = BackendStatus.error(str(exc))
            raise BackendError(str(exc)) from None
        self._sample = sample
        return sample.encoder_count / self._counts_per_metre - self.zero

    def _write(self, t: float, extender_signal: float, clamp_signal: float) -> None:
        if self.link.armed:
            self.link.send_command(extender_signal, clamp_signal)
        # not armed: the device holds its safe state; the error was raised by read

    def clamp_voltage(self) -> float:
        """Clamp amplifier output estimated from the clamp signal the device applies (V)."""
        if self._sample is None:
            return 0.0
        amp = self.params.amplifier
        return min(max(self._sample.clamp_signal * amp.gain, 0.0), amp.max_output_voltage)

    # -- homing ----------------------------------------------------------------------
    @property
    def index_latched(self) -> bool:
        """The index mark latched since the channel was armed."""
        return self._sample is not None and self._sample.index_latched

    @property
    def index_position(self) -> float:
        """Where the index latched, in the backend's current frame (m; nan if not)."""
        if not self.index_latched:
            return math.nan
        return self._sample.index_count / self._counts_per_metre - self.zero

    def rearm_index(self) -> None:
        """Re-arm the index latch (the device re-arms it on ARM): disarm and arm again."""
        try:
            self.link.disarm(timeout=0.5)
            self.link.clear_fault()
            self.link.arm()
        except DeviceLinkError as exc:
            self._status = BackendStatus.error(str(exc))
            raise BackendError(str(exc)) from None

    def set_zero(self, zero: float) -> None:
        """Make ``zero`` (m, in the current frame) the axis' zero; the axis is homed."""
        self.zero += float(zero)
        self.homed = True
        self.notice = ''

    # -- diagnostics -----------------------------------------------------------------
    def diagnostics(self) -> dict[str, str]:
        """Link figures for ``/diagnostics`` (strings)."""
        link = self.link
        out = {f'link {k.replace("_", " ")}': str(v)
               for k, v in link.counters.as_dict().items()}
        rtt = link.round_trips.summary()
        out.update({f'round trip {k} (us)': f'{v * 1e6:.0f}' if math.isfinite(v) else 'n/a'
                    for k, v in rtt.items()})
        if link.info is not None:
            i = link.info
            out.update({'device': f'{i.host}:{i.port} id {i.device_id} firmware {i.firmware}',
                        'device channel': f'{i.channel_name} ({i.channel_index + 1} of '
                                          f'{i.channel_count})',
                        'device boot id': f'{i.boot_id:#010x}'})
        out['homed'] = str(self.homed)
        if self.notice:
            out['notice'] = self.notice
        return out
