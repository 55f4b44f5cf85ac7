"""Axis backends: the hardware (or its simulation) behind one axis' control loop.

ROS-free. :class:`AxisBackend` is shaped like ros2_control's ``SystemInterface``: a small
lifecycle (``configure`` -> ``activate`` -> ``read``/``write`` ... -> ``deactivate``) and a
:class:`BackendStatus`. The live loop (:mod:`piezoworm_ros.core.axis_loop`) calls, once
per sample ``t_k``: ``read(t_k)`` (encoder position, m), then the controller, then
``write(t_k, extender_signal, clamp_signal)`` (signal volts, 0-10 V, zero-order hold until
the next write). A call in the wrong lifecycle state raises
:class:`~piezoworm_ros.core.errors.BackendError`.

Lifecycle states: ``unconfigured`` -(configure)-> ``inactive`` -(activate)-> ``active``
-(deactivate)-> ``inactive``. ``configure`` is allowed again while inactive (new
parameters). ``read``/``write`` are allowed only while active.

:class:`SimulatedBackend` drives the core's :class:`~piezoworm_ros.core.plant.PiezowormPlant`:
each ``write`` advances the plant by exactly one sample with the written signals held;
``read`` returns the slide position with seeded white noise, quantised to the encoder
resolution.

A hardware backend on a real-time I/O link (next issue) must:

* set ``clocked = True`` when the link paces the samples: ``read(t)`` then blocks until
  the encoder value latched at the link's next sample instant arrives, and the loop stops
  pacing itself with ``time.monotonic`` (it still batches the reference computation);
* latch the encoder at the sample instant (not at the call), and apply ``write`` within
  the same sample period (the zero-order hold is the amplifier's); a missed deadline is
  reported, not hidden: ``status`` turns to an error with the reason and ``read``/``write``
  raise :class:`BackendError`, which makes the loop fault the axis;
* implement the fail-safe in hardware too: on ``deactivate``, on link loss or on a
  watchdog timeout the amplifiers' clamp output goes to 0 V (the normally-clamped clamp
  then holds the slide) and the extender output is held or ramped down slowly;
* return the clamp amplifier's output voltage from :meth:`AxisBackend.clamp_voltage`
  if it is measured (the default estimates it from the last written clamp signal);
* keep per-call work small (no allocation, no logging in ``read``/``write``).
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import numpy as np

from piezoworm_ros.core.errors import BackendError
from piezoworm_ros.core.params import AxisParameters
from piezoworm_ros.core.plant import PiezowormPlant, quantise

UNCONFIGURED = 'unconfigured'
INACTIVE = 'inactive'
ACTIVE = 'active'

_NOISE_BLOCK = 4096


@dataclass(frozen=True)
class BackendStatus:
    """Health of a backend: ``ok``, or not with a ``reason``."""

    ok: bool = True
    reason: str = ''

    @classmethod
    def error(cls, reason: str) -> 'BackendStatus':
        """An error status with its reason."""
        return cls(False, str(reason))

    def __str__(self) -> str:
        return 'ok' if self.ok else f'error: {self.reason}'


class AxisBackend(abc.ABC):
    """One axis' actuator I/O, in the shape of ros2_control's ``SystemInterface``.

    Subclasses implement the ``_on_*`` hooks and ``_read``/``_write``; the public methods
    enforce the lifecycle. ``read``/``write`` are on the loop's hot path: the state check
    is one comparison.
    """

    #: True when ``read`` blocks until the I/O link's next sample (the link is the clock).
    clocked = False

    def __init__(self) -> None:
        self._lifecycle = UNCONFIGURED
        self._status = BackendStatus()
        self._params: AxisParameters | None = None
        self._last_clamp_signal = 0.0

    # -- lifecycle -------------------------------------------------------------------
    @property
    def lifecycle_state(self) -> str:
        """``'unconfigured'``, ``'inactive'`` or ``'active'``."""
        return self._lifecycle

    @property
    def params(self) -> AxisParameters:
        """The parameters of the last ``configure``."""
        if self._params is None:
            raise BackendError('backend is not configured')
        return self._params

    @property
    def status(self) -> BackendStatus:
        """Current health (ok, or error with a reason)."""
        return self._status

    def configure(self, params: AxisParameters) -> None:
        """Take the axis parameters; allowed while unconfigured or inactive."""
        if self._lifecycle == ACTIVE:
            raise BackendError('configure: backend is active; deactivate it first')
        if not isinstance(params, AxisParameters):
            raise BackendError(f'configure: expected AxisParameters, got {type(params).__name__}')
        self._on_configure(params)
        self._params = params
        self._lifecycle = INACTIVE

    def activate(self) -> None:
        """Start I/O; allowed only while inactive."""
        if self._lifecycle != INACTIVE:
            raise BackendError(f'activate: backend is {self._lifecycle}, not inactive')
        self._on_activate()
        self._lifecycle = ACTIVE

    def deactivate(self) -> None:
        """Stop I/O in the fail-safe state (clamp 0 V); allowed only while active."""
        if self._lifecycle != ACTIVE:
            raise BackendError(f'deactivate: backend is {self._lifecycle}, not active')
        try:
            self._on_deactivate()
        finally:
            self._lifecycle = INACTIVE

    def clear_error(self) -> BackendStatus:
        """Try to recover from an error (fault reset); returns the new status."""
        self._on_clear_error()
        return self._status

    # -- I/O -------------------------------------------------------------------------
    def read(self, t: float) -> float:
        """Encoder position (m) at sample time ``t`` (s, loop time base)."""
        if self._lifecycle != ACTIVE:
            raise BackendError(f'read: backend is {self._lifecycle}, not active')
        return self._read(t)

    def write(self, t: float, extender_signal: float, clamp_signal: float) -> None:
        """Apply the signals (V) for the sample starting at ``t`` (zero-order hold)."""
        if self._lifecycle != ACTIVE:
            raise BackendError(f'write: backend is {self._lifecycle}, not active')
        self._last_clamp_signal = clamp_signal
        self._write(t, extender_signal, clamp_signal)

    def warm_up(self) -> None:
        """Compile / prime whatever ``read``/``write`` use, without touching the outputs."""

    def clamp_voltage(self) -> float:
        """Clamp amplifier output (V); default: estimated from the last clamp signal."""
        amp = self.params.amplifier
        return min(max(self._last_clamp_signal * amp.gain, 0.0), amp.max_output_voltage)

    # -- hooks -----------------------------------------------------------------------
    @abc.abstractmethod
    def _on_configure(self, params: AxisParameters) -> None:
        """Prepare for ``params`` (raise BackendError if impossible)."""

    def _on_activate(self) -> None:
        """Start I/O."""

    def _on_deactivate(self) -> None:
        """Put the outputs in the fail-safe state and stop I/O."""

    def _on_clear_error(self) -> None:
        """Recover from an error if possible (default: nothing to do)."""

    @abc.abstractmethod
    def _read(self, t: float) -> float:
        """Encoder position (m)."""

    @abc.abstractmethod
    def _write(self, t: float, extender_signal: float, clamp_signal: float) -> None:
        """Apply the signals (V)."""


class SimulatedBackend(AxisBackend):
    """The core's plant as a backend: each ``write`` advances it by one sample.

    Parameters
    ----------
    params : AxisParameters, optional
        If given, the backend is configured with them at once.
    seed : int
        Seed of the encoder-noise generator (numpy ``default_rng``).
    initial_position : float
        Slide position at configure (m).
    """

    def __init__(self, params: AxisParameters | None = None, seed: int = 0,
                 initial_position: float = 0.0) -> None:
        super().__init__()
        self.seed = int(seed)
        self.initial_position = float(initial_position)
        self.plant: PiezowormPlant | None = None
        self._load_force = 0.0
        self._injected: str | None = None
        self._rng = np.random.default_rng(self.seed)
        self._noise: list[float] = []
        self._noise_index = 0
        self._resolution = 1.0
        self._noise_std = 0.0
        if params is not None:
            self.configure(params)

    def _on_configure(self, params: AxisParameters) -> None:
        sup = params.supervisor
        clamp = sup.signal_max if sup.start_on_nu else sup.signal_min
        self.plant = PiezowormPlant(params.plant, params.amplifier, params.sample_time,
                                    extender_signal=sup.initial_extender_signal,
                                    clamp_signal=clamp)
        self.plant.reset(sup.initial_extender_signal, clamp,
                         slide_position=self.initial_position)
        self._last_clamp_signal = clamp
        self._resolution = params.encoder.resolution
        self._noise_std = params.encoder.noise_std
        self._rng = np.random.default_rng(self.seed)
        self._refill_noise()

    def warm_up(self) -> None:
        """Compile the plant kernel and the encoder model on copies of the state."""
        if self._params is None:
            return
        p = self._params
        spare = PiezowormPlant(p.plant, p.amplifier, p.sample_time)   # not the live one
        spare.step(p.supervisor.initial_extender_signal, p.supervisor.signal_max, 0.0)
        spare.step(p.supervisor.initial_extender_signal, p.supervisor.signal_min, 0.0)
        quantise(spare.slide_position, 0.0, self._resolution)

    def _refill_noise(self) -> None:
        self._noise = (self._rng.standard_normal(_NOISE_BLOCK) * self._noise_std).tolist()
        self._noise_index = 0

    def _on_deactivate(self) -> None:
        # Fail-safe: clamp signal 0 V (the NC clamp holds), extender held. The plant is
        # not advanced while inactive (no time passes for it).
        self._last_clamp_signal = 0.0

    def _on_clear_error(self) -> None:
        self._injected = None
        self._status = BackendStatus()

    def _read(self, t: float) -> float:
        if self._injected is not None:
            raise BackendError(self._injected)
        i = self._noise_index
        if i >= _NOISE_BLOCK:
            self._refill_noise()
            i = 0
        self._noise_index = i + 1
        return quantise(self.plant.slide_position, self._noise[i], self._resolution)

    def _write(self, t: float, extender_signal: float, clamp_signal: float) -> None:
        if self._injected is not None:
            raise BackendError(self._injected)
        self.plant.step(extender_signal, clamp_signal, self._load_force)

    # -- simulation only -------------------------------------------------------------
    def set_load_force(self, newtons: float) -> None:
        """External force on the slide (N) from the next sample on (fault tests)."""
        value = float(newtons)
        if not math.isfinite(value):
            raise BackendError(f'set_load_force: must be finite, got {value!r}')
        self._load_force = value

    @property
    def load_force(self) -> float:
        """External force on the slide (N)."""
        return self._load_force

    def inject_error(self, reason: str) -> None:
        """Make ``read``/``write`` fail with ``reason`` until :meth:`clear_error` (tests)."""
        self._injected = f'simulated I/O error: {reason}'
        self._status = BackendStatus.error(self._injected)

    def clamp_voltage(self) -> float:
        """Clamp amplifier output of the simulated amplifier (V)."""
        return self.plant.clamp_voltage if self.plant is not None else 0.0

    @property
    def true_position(self) -> float:
        """Slide position without encoder noise and quantisation (m)."""
        return self.plant.slide_position
