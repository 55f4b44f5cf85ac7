"""
The backend interface: one axis' actuator I/O, as a driver author implements it.

ROS-free and light: this module imports only the standard library, so a driver package
depends on nothing else of ours. :class:`AxisBackend` is shaped like ros2_control's
``SystemInterface``: lifecycle hooks that return an explicit :class:`HookResult`, ``read``
returning the :class:`Reading` latched at the sample instant with its status bits, and
``write``. The controller, the sample batching and the ROS node are not part of it.

Lifecycle (the public methods enforce the order; a call in the wrong state, or a hook that
returns a failure, raises :class:`~piezoworm_ros.core.errors.BackendError` with the reason)::

    unconfigured -(configure)-> inactive -(activate)-> active -(deactivate)-> inactive
    inactive -(cleanup)-> unconfigured

* ``configure(settings, sample_rate)``: take the driver's own settings (an instance of the
  class' :attr:`AxisBackend.settings_type`), connect and handshake; allowed again while
  inactive (new settings);
* ``activate``: arm the outputs; from now on the loop calls, once per sample ``t_k``,
  ``read(t_k)`` then ``write(t_k, extender_signal, clamp_signal)``;
* ``deactivate``: the fail-safe: clamp output 0 V (the normally-clamped clamp holds the
  slide), extender held or ramped down slowly; stop I/O;
* ``cleanup``: disconnect.

A backend on a real-time I/O link must:

* set ``clocked = True`` when the link paces the samples: ``read(t)`` then blocks until
  the encoder value latched at the link's next sample instant arrives, and the loop stops
  pacing itself with ``time.monotonic``; and give :attr:`AxisBackend.device_time`, the
  device's time of the sample ``read`` returned last (where the device is the ROS clock,
  as an emulator in lockstep publishing ``/clock``, the loop maps its time from it);
* latch the encoder at the sample instant (not at the call), and apply ``write`` within the
  same sample period (the zero-order hold is the amplifier's); a missed deadline or a
  device fault is reported, not hidden: set the status bits of the :class:`Reading`
  (``STATUS_FAULT`` makes the loop fault the axis with :attr:`AxisBackend.status`'s
  reason), or raise :class:`BackendError` from ``read``/``write``;
* implement the fail-safe in hardware too: on link loss or a watchdog timeout the
  amplifiers' clamp output goes to 0 V;
* keep per-call work small (no logging, little allocation in ``read``/``write``).

Backends are found by name through the entry-point group :data:`ENTRY_POINT_GROUP`
(:func:`backend_names`, :func:`load_backend`), so a lab adds its own backend package
without editing ours::

    # its setup.py / pyproject.toml
    entry_points={'piezoworm_ros.backends': ['mylab = mylab_backend:MyLabBackend']}
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from importlib import metadata
import math
from typing import Any, ClassVar, NamedTuple

from piezoworm_ros.core.errors import BackendError
from piezoworm_ros.core.parameters import ParamSpec, value_range

UNCONFIGURED = 'unconfigured'
INACTIVE = 'inactive'
ACTIVE = 'active'

#: Entry-point group of the backend registry: ``name = module:BackendClass``.
ENTRY_POINT_GROUP = 'piezoworm_ros.backends'

# Status bits of a Reading (bit set = condition present).
STATUS_FAULT = 1 << 0             # the backend latched a fault (reason: AxisBackend.status)
STATUS_STALE = 1 << 1             # the value is not from this sample (a late link)
STATUS_WATCHDOG_TRIPPED = 1 << 2  # the device's watchdog fired (outputs in fail-safe)
STATUS_AMPLIFIER_FAULT = 1 << 3
STATUS_LIMIT_POSITIVE = 1 << 4    # an end-of-travel switch is active
STATUS_LIMIT_NEGATIVE = 1 << 5
STATUS_INDEX_LATCHED = 1 << 6     # the encoder index was seen since activation (homing)
#: Bits that make the loop fault the axis.
FAULT_BITS = STATUS_FAULT | STATUS_WATCHDOG_TRIPPED | STATUS_AMPLIFIER_FAULT


class Reading(NamedTuple):
    """
    One sample as the backend latched it.

    Attributes
    ----------
    position : float
        Encoder position, m, latched at the sample instant.
    status : int
        ``STATUS_*`` bits (0: healthy, nothing to report).
    clamp_voltage : float
        Clamp amplifier output at the sample, V, if measured; ``nan`` if not (the loop
        then estimates it from the written clamp signal).

    """

    position: float
    status: int = 0
    clamp_voltage: float = math.nan


@dataclass(frozen=True)
class HookResult:
    """The explicit result of a lifecycle hook: success, or failure with the reason."""

    ok: bool = True
    reason: str = ''

    @classmethod
    def success(cls) -> 'HookResult':
        """Make the result of a hook that did its work."""
        return cls(True, '')

    @classmethod
    def failure(cls, reason: str) -> 'HookResult':
        """Make the result of a hook that failed, with the reason the caller raises."""
        return cls(False, str(reason))


@dataclass(frozen=True)
class BackendStatus:
    """Health of a backend: ``ok``, or not with a ``reason``."""

    ok: bool = True
    reason: str = ''

    @classmethod
    def error(cls, reason: str) -> 'BackendStatus':
        """Make an error status with its reason."""
        return cls(False, str(reason))

    def __str__(self) -> str:
        return 'ok' if self.ok else f'error: {self.reason}'


class BackendParameter(ParamSpec):
    """
    One driver setting as the node declares it (``<backend>.<key>``): a :class:`ParamSpec`.

    Its name is its key in :attr:`AxisBackend.parameters` (the node adds the prefix).
    ``default`` gives the type (bool, int, float or str); ``low``/``high`` bound a number;
    ``live`` settings may change while active (:meth:`AxisBackend.apply_setting`); the
    others are read at startup only (the node marks them so in their descriptors).
    """

    def __init__(self, default: Any, description: str, low: float | None = None,
                 high: float | None = None, live: bool = False, unit: str = '') -> None:
        super().__init__('', default, description, value_range(low, high), unit,
                         startup_only=not live)

    @property
    def live(self) -> bool:
        """Whether the setting may change while the backend is active."""
        return not self.startup_only


class AxisBackend(abc.ABC):
    """
    One axis' actuator I/O (see the module docstring).

    Subclasses set :attr:`settings_type`, implement the ``_on_*`` hooks (each returns a
    :class:`HookResult`) and ``_read``/``_write``; the public methods enforce the
    lifecycle. ``read``/``write`` are on the loop's hot path: the state check is one
    comparison.
    """

    #: True when ``read`` blocks until the I/O link's next sample (the link is the clock).
    clocked: ClassVar[bool] = False
    #: The class of the settings ``configure`` takes.
    settings_type: ClassVar[type] = dict
    #: Settings the node declares as ``<backend name>.<key>`` parameters.
    parameters: ClassVar[dict[str, BackendParameter]] = {}
    #: The node's default of ``require_homing``: True where the zero means nothing until
    #: the axis is homed (an incremental encoder on real hardware).
    requires_homing: ClassVar[bool] = False

    @classmethod
    def create(cls, values: dict[str, Any], axis: str = '') -> 'AxisBackend':
        """
        Create a backend for the axis named ``axis`` (the node's name).

        Parameters
        ----------
        values : dict
            Values of its :attr:`parameters` (keys without the prefix).
        axis : str
            The axis' name.

        Returns
        -------
        AxisBackend
            The backend, unconfigured.

        """
        return cls()

    @classmethod
    def settings_from(cls, values: dict[str, Any], axis_parameters: Any) -> Any:
        """
        Build the settings for ``configure`` from the parameter values and the axis model.

        Default: the parameter values themselves (a dict); a backend with a settings class
        of its own builds it here and validates it (BackendError with the reason).

        Parameters
        ----------
        values : dict
            Values of its :attr:`parameters` (keys without the prefix).
        axis_parameters : AxisParameters
            The axis model the node runs.

        Returns
        -------
        object
            An instance of :attr:`settings_type`.

        """
        return dict(values)

    def __init__(self) -> None:
        self._lifecycle = UNCONFIGURED
        self._status = BackendStatus()
        self._settings: Any = None
        self._last_clamp_signal = 0.0
        self._last_extender_signal = 0.0

    # -- lifecycle -------------------------------------------------------------------
    @property
    def lifecycle_state(self) -> str:
        """``'unconfigured'``, ``'inactive'`` or ``'active'``."""
        return self._lifecycle

    @property
    def settings(self) -> Any:
        """Last ``configure``'s settings."""
        if self._settings is None:
            raise BackendError('backend is not configured')
        return self._settings

    @property
    def status(self) -> BackendStatus:
        """Health now (ok, or error with a reason)."""
        return self._status

    @property
    def homed(self) -> bool:
        """Whether the position's zero means something (False: an unhomed incremental encoder)."""
        return True

    @property
    def device_time(self) -> float | None:
        """
        Device time of the sample ``read`` returned last, s (tick / sample rate).

        None where the backend has no clock of its own (not ``clocked``) or before its
        first sample.
        """
        return None

    @property
    def limit_switches(self) -> tuple[bool, bool]:
        """(negative, positive): the end-of-travel switches active at the latest sample."""
        return False, False

    # -- homing (an encoder with an index mark) --------------------------------------
    @property
    def index_latched(self) -> bool:
        """Whether the index mark latched since :meth:`rearm_index` (or activation)."""
        return False

    @property
    def index_position(self) -> float:
        """Where the index latched, m, in the current frame (nan if it did not)."""
        return math.nan

    def rearm_index(self) -> None:
        """Forget the index latch, so that the next crossing latches (start of homing)."""
        raise BackendError(f'{type(self).__name__} has no encoder index: it cannot be homed')

    def set_zero(self, zero: float) -> None:
        """
        Make ``zero`` the axis' zero; the axis is homed.

        Positions read afterwards are ``old position - zero``.

        Parameters
        ----------
        zero : float
            The new zero (m, in the current frame).

        """
        raise BackendError(f'{type(self).__name__} has no encoder index: it cannot be homed')

    def diagnostics(self) -> dict[str, str]:
        """Return the backend's own figures for the node's ``/diagnostics`` (name -> text)."""
        return {}

    @property
    def last_clamp_signal(self) -> float:
        """Clamp signal of the last ``write`` (V; 0 V after ``deactivate``)."""
        return self._last_clamp_signal

    @property
    def last_extender_signal(self) -> float:
        """Signal of the extender at the last ``write`` (V)."""
        return self._last_extender_signal

    @staticmethod
    def _check(result: HookResult, what: str) -> None:
        if not isinstance(result, HookResult):
            raise BackendError(f'{what}: the hook returned {result!r}, not a HookResult')
        if not result.ok:
            raise BackendError(f'{what}: {result.reason}')

    def configure(self, settings: Any, sample_rate: float | None = None) -> None:
        """
        Take the settings and connect; allowed while not active.

        Parameters
        ----------
        settings : object
            An instance of :attr:`settings_type`.
        sample_rate : float, optional
            The loop's control rate (Hz), for a backend to check against its own.

        """
        if self._lifecycle == ACTIVE:
            raise BackendError('configure: backend is active; deactivate it first')
        if not isinstance(settings, self.settings_type):
            raise BackendError(f'configure: expected {self.settings_type.__name__}, got '
                               f'{type(settings).__name__}')
        self._check(self._on_configure(settings, sample_rate), 'configure')
        self._settings = settings
        self._lifecycle = INACTIVE

    def cleanup(self) -> None:
        """Disconnect; allowed only while inactive."""
        if self._lifecycle != INACTIVE:
            raise BackendError(f'cleanup: backend is {self._lifecycle}, not inactive')
        self._check(self._on_cleanup(), 'cleanup')
        self._lifecycle = UNCONFIGURED

    def activate(self) -> None:
        """Arm the outputs and start I/O; allowed only while inactive."""
        if self._lifecycle != INACTIVE:
            raise BackendError(f'activate: backend is {self._lifecycle}, not inactive')
        self._check(self._on_activate(), 'activate')
        self._lifecycle = ACTIVE

    def deactivate(self) -> None:
        """
        Fail-safe (clamp 0 V) and stop I/O; allowed only while active.

        The backend is inactive afterwards even if the hook reports a failure (which is
        raised after): the loop must not keep driving a backend that tried to stop.
        """
        if self._lifecycle != ACTIVE:
            raise BackendError(f'deactivate: backend is {self._lifecycle}, not active')
        try:
            result = self._on_deactivate()
        finally:
            self._lifecycle = INACTIVE
            self._last_clamp_signal = 0.0
        self._check(result, 'deactivate')

    def clear_error(self) -> BackendStatus:
        """Try to recover from an error (fault reset); returns the new status."""
        self._on_clear_error()
        return self._status

    def apply_setting(self, key: str, value: Any) -> None:
        """
        Change a ``live`` setting (:attr:`parameters`) now; BackendError if refused.

        Parameters
        ----------
        key : str
            The setting's key (without the prefix).
        value : object
            Its new value.

        """
        spec = self.parameters.get(key)
        if spec is None or not spec.live:
            raise BackendError(f'{key}: not a live setting of this backend')
        self._check(self._on_setting(key, value), key)

    # -- I/O -------------------------------------------------------------------------
    def read(self, t: float) -> Reading:
        """
        Return the sample latched at sample time ``t``.

        Parameters
        ----------
        t : float
            Sample time (s, the loop's time base).

        Returns
        -------
        Reading
            Position, status bits and clamp voltage at the sample.

        """
        if self._lifecycle != ACTIVE:
            raise BackendError(f'read: backend is {self._lifecycle}, not active')
        return self._read(t)

    def write(self, t: float, extender_signal: float, clamp_signal: float) -> None:
        """
        Apply the signals for the sample starting at ``t`` (zero-order hold).

        Parameters
        ----------
        t : float
            Sample time (s, the loop's time base).
        extender_signal, clamp_signal : float
            Amplifier inputs (V).

        """
        if self._lifecycle != ACTIVE:
            raise BackendError(f'write: backend is {self._lifecycle}, not active')
        self._last_clamp_signal = clamp_signal
        self._last_extender_signal = extender_signal
        self._write(t, extender_signal, clamp_signal)

    def warm_up(self) -> None:
        """Compile / prime whatever ``read``/``write`` use, without touching the outputs."""

    # -- hooks -----------------------------------------------------------------------
    @abc.abstractmethod
    def _on_configure(self, settings: Any, sample_rate: float | None) -> HookResult:
        """Prepare for ``settings``, connect, handshake."""

    def _on_cleanup(self) -> HookResult:
        """Disconnect."""
        return HookResult.success()

    def _on_activate(self) -> HookResult:
        """Arm the outputs, start I/O."""
        return HookResult.success()

    def _on_deactivate(self) -> HookResult:
        """Put the outputs in the fail-safe state (clamp 0 V) and stop I/O."""
        return HookResult.success()

    def _on_clear_error(self) -> None:
        """Recover from an error if possible (default: nothing to do)."""

    def _on_setting(self, key: str, value: Any) -> HookResult:
        """Apply a live setting (default: refused)."""
        return HookResult.failure(f'{key}: cannot change while running')

    @abc.abstractmethod
    def _read(self, t: float) -> Reading:
        """Return the latched sample."""

    @abc.abstractmethod
    def _write(self, t: float, extender_signal: float, clamp_signal: float) -> None:
        """Apply the signals (V)."""


# -- registry ------------------------------------------------------------------------
def backend_names() -> list[str]:
    """Names of the backends registered in :data:`ENTRY_POINT_GROUP`, sorted."""
    return sorted({ep.name for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)})


def load_backend(name: str) -> type[AxisBackend]:
    """
    Return the backend class registered as ``name``.

    Parameters
    ----------
    name : str
        The entry point's name in :data:`ENTRY_POINT_GROUP`.

    Returns
    -------
    type
        The :class:`AxisBackend` subclass.

    Raises
    ------
    BackendError
        With the registered names, if none is ``name`` or it cannot be loaded.

    """
    found = [ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
    if not found:
        raise BackendError(f'unknown backend {name!r} (available: '
                           f'{", ".join(backend_names()) or "none"})')
    try:
        cls = found[0].load()
    except Exception as exc:   # a broken plugin must say so, not crash the node
        raise BackendError(f'backend {name!r}: cannot load {found[0].value}: {exc}') from None
    if not (isinstance(cls, type) and issubclass(cls, AxisBackend)):
        raise BackendError(f'backend {name!r}: {found[0].value} is not an AxisBackend')
    return cls
