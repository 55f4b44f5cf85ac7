"""
``backend: device``: one axis on a channel of the stage's I/O device (ROS-free).

:class:`DeviceBackend` is an :class:`~piezoworm_ros.core.backends.base.AxisBackend` over a
:class:`~piezoworm_ros.core.device.link.DeviceLink`. It is *clocked*: ``read`` blocks until
the device's SAMPLE of the next tick arrives (the device is the clock), ``write`` answers it
with the COMMAND for that tick. Lifecycle: ``configure`` handshakes (version and layout
checked) and sends CONFIG; ``activate`` clears the device's latched fault and arms;
``deactivate`` disarms (the device goes to its safe state: clamp 0 V); ``clear_error``
reconnects with a new session, configures, clears and arms again, so that the loop can
hold where the axis is; it never moves by itself.

Positions are ``encoder_count / counts_per_metre - zero``; :meth:`DeviceBackend.set_zero`
sets ``zero`` after homing. A device that rebooted (another ``boot_id`` at the reconnect)
has lost its count: the backend is then no longer homed and :attr:`notice` says so.

That is the per-tick mode (``device.control: host``), which needs a realtime host. With
``device.control: device`` (the default) the device closes the loop itself and the axis node
streams setpoints to it instead (:class:`~piezoworm_ros.core.axis.device_loop.StreamingLoop`
over :class:`~piezoworm_ros.core.device.link.DeviceStream`); the settings here configure both
(:meth:`DeviceBackend.streams`, :func:`check_device`).
"""

from __future__ import annotations

import math
import time

from piezoworm_ros.core.backends.base import (AxisBackend, BackendParameter, BackendStatus,
                                              HookResult, Reading, STATUS_AMPLIFIER_FAULT,
                                              STATUS_FAULT, STATUS_INDEX_LATCHED,
                                              STATUS_LIMIT_NEGATIVE, STATUS_LIMIT_POSITIVE,
                                              STATUS_WATCHDOG_TRIPPED)
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.device.link import (ChannelConfig, DeviceInfo, DeviceLink, DeviceLinkError,
                                            DeviceStream, fault_reason, LatchedSample)
from piezoworm_ros.core.errors import BackendError, ParameterError
from piezoworm_ros.core.model.params import AxisParameters

#: While the channel is not streaming, ``read`` waits this long before it raises, so that a
#: clocked loop in fault does not spin.
IDLE_READ_PAUSE = 2e-3

_DEVICE_TO_READING = ((dp.STATUS_FAULT_LATCHED, STATUS_FAULT),
                      (dp.STATUS_WATCHDOG_TRIPPED, STATUS_WATCHDOG_TRIPPED),
                      (dp.STATUS_AMPLIFIER_FAULT, STATUS_AMPLIFIER_FAULT),
                      (dp.STATUS_LIMIT_POSITIVE, STATUS_LIMIT_POSITIVE),
                      (dp.STATUS_LIMIT_NEGATIVE, STATUS_LIMIT_NEGATIVE),
                      (dp.STATUS_INDEX_LATCHED, STATUS_INDEX_LATCHED))
#: Reading status bits for each value of the SAMPLE's status byte (one lookup per sample).
READING_STATUS = tuple(sum(ours for theirs, ours in _DEVICE_TO_READING if byte & theirs)
                       for byte in range(256))
_FAULT_STATUS = dp.STATUS_FAULT_LATCHED | dp.STATUS_WATCHDOG_TRIPPED | dp.STATUS_AMPLIFIER_FAULT
#: Who closes the axis loop (``device.control``).
CONTROL_MODES = ('device', 'host')


def check_device(info: DeviceInfo, params: AxisParameters) -> None:
    """
    Raise DeviceLinkError unless the device fits the axis model (sample rate, encoder).

    Parameters
    ----------
    info : DeviceInfo
        What the handshake said.
    params : AxisParameters
        The axis model (``sample_rate_hz``, ``encoder.resolution``).

    """
    if not math.isclose(info.sample_rate, params.sample_rate, rel_tol=1e-9):
        raise DeviceLinkError(f'the device samples at {info.sample_rate:g} Hz but '
                              f'sample_rate_hz is {params.sample_rate:g} Hz; set '
                              f'sample_rate_hz to {info.sample_rate:g}')
    resolution = 1.0 / info.counts_per_metre
    if not math.isclose(resolution, params.encoder.resolution, rel_tol=1e-6):
        raise DeviceLinkError(
            f'the device counts {info.counts_per_metre:g} counts/m '
            f'({resolution:g} m per count) but encoder.resolution is '
            f'{params.encoder.resolution:g} m; set encoder.resolution to match')


def _device_fault_code(status: int) -> int:
    """Return the fault code a SAMPLE's status byte points to (the reason's wording)."""
    if status & dp.STATUS_WATCHDOG_TRIPPED:
        return dp.FAULT_WATCHDOG
    if status & dp.STATUS_AMPLIFIER_FAULT:
        return dp.FAULT_AMPLIFIER
    return dp.FAULT_INTERNAL


class DeviceBackend(AxisBackend):
    """
    One channel of the I/O device as an axis backend.

    Settings: :class:`AxisParameters` (sample rate, encoder resolution and output limits
    are checked against the device and sent in CONFIG); node parameters ``device.*``
    (:attr:`parameters`, all startup only). The constructor takes the same values; it
    opens nothing (the socket is opened by ``configure``, in the process that runs the
    loop).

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
    settings_type = AxisParameters
    requires_homing = True
    parameters = {
        'host': BackendParameter('127.0.0.1', "the I/O device's address"),
        'port': BackendParameter(47000, "the I/O device's UDP port", 1, 65535),
        'channel': BackendParameter('', "the axis' channel name on the device ('': the "
                                    "node's name)"),
        'watchdog_timeout': BackendParameter(
            2e-3, "the device's watchdog: no command for this long puts the channel in its "
            'safe state (clamp 0 V)', 1e-4, 1.0, unit='s'),
        'connect_timeout': BackendParameter(
            1.0, 'wait for the handshake and each request (~/reset_fault reconnects '
            "within the loop's 2 s command timeout)", 1e-3, 1.5, unit='s'),
        'sample_timeout': BackendParameter(
            0.02, 'control host: no SAMPLE for this long faults the axis (link lost)',
            1e-3, 10.0, unit='s'),
        'control': BackendParameter(
            'device', "who closes the 10 kHz loop: 'device' (the device runs it, the node "
            "streams setpoints stream_lookahead ahead) or 'host' (per-tick SAMPLE/COMMAND "
            'exchange, watchdog_timeout; needs a realtime host)'),
        'stream_lookahead': BackendParameter(
            0.05, 'control device: setpoints kept queued on the device ahead of its tick (the '
            "stage's lookahead stays above it)", 0.01, 0.5, unit='s'),
        'link_timeout': BackendParameter(
            0.05, 'control device: no frame from the host for this long and the device stops '
            'with the ramp and holds under closed loop; no sample batch for this long plus '
            'stream_lookahead faults the axis (link lost)', 1e-3, 10.0, unit='s'),
        'hold_timeout': BackendParameter(
            1.0, 'control device: held that long without the host, the device goes to its '
            'safe state (clamp 0 V, fault latched)', 0.0, 60.0, unit='s'),
    }

    @classmethod
    def streams(cls, values: dict) -> bool:
        """Whether ``device.*`` values put the device in charge of the loop (control device)."""
        control = values.get('control', cls.parameters['control'].default)
        if control not in CONTROL_MODES:
            raise ParameterError(f'device.control must be one of {", ".join(CONTROL_MODES)}, '
                                 f'got {control!r}')
        return control == 'device'

    @classmethod
    def stream_transport(cls, values: dict, axis: str, params: AxisParameters) -> DeviceStream:
        """Return the streaming session's transport from ``device.*`` (not open yet)."""
        v = {key: values.get(key, spec.default) for key, spec in cls.parameters.items()}
        link = DeviceLink(str(v['host']), v['port'], str(v['channel']) or axis,
                          v['connect_timeout'], v['sample_timeout'])
        return DeviceStream(link, lambda info: check_device(info, params))

    @classmethod
    def stream_options(cls, values: dict) -> dict:
        """Return the StreamingLoop settings among ``device.*`` (keyword arguments)."""
        v = {key: values.get(key, spec.default) for key, spec in cls.parameters.items()}
        return {'lookahead': float(v['stream_lookahead']),
                'link_timeout': float(v['link_timeout']),
                'hold_timeout': float(v['hold_timeout']),
                # by then a device that got no block ran dry: its silence is no hiccup
                'batch_timeout': float(v['link_timeout']) + float(v['stream_lookahead'])}

    @classmethod
    def create(cls, values: dict, axis: str = '') -> 'DeviceBackend':
        """Create the backend from ``device.*`` (see :meth:`AxisBackend.create`)."""
        v = {key: values.get(key, spec.default) for key, spec in cls.parameters.items()}
        return cls(str(v['host']), v['port'], str(v['channel']) or axis,
                   v['watchdog_timeout'], v['connect_timeout'], v['sample_timeout'])

    @classmethod
    def settings_from(cls, values: dict, axis_parameters: AxisParameters) -> AxisParameters:
        """Return the axis model: ``configure`` checks the device against it."""
        return axis_parameters

    def __init__(self, host: str = '127.0.0.1', port: int = 47000, channel: str = 'x',
                 watchdog_timeout: float = 2e-3, connect_timeout: float = 1.0,
                 sample_timeout: float = 0.02) -> None:
        super().__init__()
        for name, value in (('watchdog_timeout', watchdog_timeout),
                            ('connect_timeout', connect_timeout),
                            ('sample_timeout', sample_timeout)):
            low, high = self.parameters[name].low, self.parameters[name].high
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and math.isfinite(value) and low <= value <= high):
                raise ParameterError(f'device.{name} must be in [{low:g}, {high:g}] s, '
                                     f'got {value!r}')
        if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
            raise ParameterError(f'device.port must be an integer in [1, 65535], got {port!r}')
        if not channel:
            raise ParameterError("device.channel: no channel name (and no axis name for '')")
        self.watchdog_timeout = float(watchdog_timeout)
        self.link = DeviceLink(host, port, channel, connect_timeout, sample_timeout)
        self.zero = 0.0
        self._homed = False
        self.notice = ''
        self._counts_per_metre = 1.0
        self._sample_rate = 1.0
        self._clamp_gain = 1.0
        self._clamp_max = math.inf
        self._sample: LatchedSample | None = None

    @property
    def params(self) -> AxisParameters:
        """Axis model of the last ``configure``."""
        return self.settings

    @property
    def homed(self) -> bool:
        """Whether the axis' zero is set from the index mark (and the device has not rebooted)."""
        return self._homed

    @property
    def device_time(self) -> float | None:
        """Device time of the latest SAMPLE, s: its tick over the device's sample rate."""
        sample = self._sample
        return None if sample is None else sample.tick / self._sample_rate

    # -- lifecycle hooks -------------------------------------------------------------
    def _on_configure(self, params: AxisParameters, sample_rate: float | None) -> HookResult:
        try:
            self._connect(params)
        except BackendError as exc:
            return HookResult.failure(str(exc))
        amp = params.amplifier
        self._clamp_gain, self._clamp_max = amp.gain, amp.max_output_voltage
        return HookResult.success()

    def _connect(self, params: AxisParameters) -> DeviceInfo:
        """Open (or reopen) the link, check the rate, send CONFIG; BackendError if refused."""
        try:
            info = self.link.open()
        except DeviceLinkError as exc:
            raise BackendError(str(exc)) from None
        try:
            check_device(info, params)
        except DeviceLinkError as exc:
            self.link.close()
            raise BackendError(str(exc)) from None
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
        self._sample_rate = info.sample_rate
        if self.link.rebooted:
            self._homed = False
            self.zero = 0.0
            self.notice = 'device rebooted: the axis must be homed again'
        return info

    def _arm(self) -> None:
        try:
            self.link.clear_fault()
            self.link.arm()
        except DeviceLinkError as exc:
            raise BackendError(str(exc)) from None
        self._status = BackendStatus()

    def _on_activate(self) -> HookResult:
        try:
            self._arm()
        except BackendError as exc:
            return HookResult.failure(str(exc))
        return HookResult.success()

    def _on_deactivate(self) -> HookResult:
        # the device's safe state: clamp 0 V, extender held
        if self.link.connected:
            try:
                self.link.disarm(timeout=0.2)
            except DeviceLinkError:
                pass      # the watchdog gets there within watchdog_timeout anyway
        return HookResult.success()

    def _on_cleanup(self) -> HookResult:
        self.link.close()
        self._sample = None
        return HookResult.success()

    def _on_clear_error(self) -> None:
        """Reconnect (a new session, re-handshake), configure, clear and arm; then hold."""
        if self._status.ok and self.link.armed:
            return
        try:
            self._connect(self.params)
            if self._lifecycle == 'active':
                self._arm()
            self._status = BackendStatus()
        except BackendError as exc:
            self._status = BackendStatus.error(str(exc))

    # -- I/O -------------------------------------------------------------------------
    def _read(self, t: float) -> Reading:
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
        device_status = sample.status
        if device_status & _FAULT_STATUS and self._status.ok:
            self._status = BackendStatus.error(
                fault_reason(_device_fault_code(device_status), device_status))
        clamp = min(max(sample.clamp_signal * self._clamp_gain, 0.0), self._clamp_max)
        return Reading(sample.encoder_count / self._counts_per_metre - self.zero,
                       READING_STATUS[device_status & 0xFF], clamp)

    def _write(self, t: float, extender_signal: float, clamp_signal: float) -> None:
        if self.link.armed:
            self.link.send_command(extender_signal, clamp_signal)
        # not armed: the device holds its safe state; the error was raised by read

    @property
    def limit_switches(self) -> tuple[bool, bool]:
        """(negative, positive) end-of-travel switches, from the latest SAMPLE's status."""
        status = self._sample.status if self._sample is not None else 0
        return bool(status & dp.STATUS_LIMIT_NEGATIVE), bool(status & dp.STATUS_LIMIT_POSITIVE)

    # -- homing ----------------------------------------------------------------------
    @property
    def index_latched(self) -> bool:
        """Whether the index mark latched since the channel was armed."""
        return self._sample is not None and self._sample.index_latched

    @property
    def index_position(self) -> float:
        """Where the index latched, in the backend's current frame (m; nan if not)."""
        if not self.index_latched:
            return math.nan
        return self._sample.index_count / self._counts_per_metre - self.zero

    def rearm_index(self) -> None:
        """Re-arm the index latch (the device re-arms it on ARM): disarm and arm again."""
        self._sample = None   # the latch of the samples before the re-arm is forgotten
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
        self._homed = True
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
