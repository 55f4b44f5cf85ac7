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

from piezoworm_ros.core.controller import C_SWITCHES, CompositeController, controller_step
from piezoworm_ros.core.errors import BackendError
from piezoworm_ros.core.params import AxisParameters
from piezoworm_ros.core.plant import PiezowormPlant, quantise
from piezoworm_ros.core.simulation import closed_loop_kernel

UNCONFIGURED = 'unconfigured'
INACTIVE = 'inactive'
ACTIVE = 'active'

_NOISE_BLOCK = 4096


@dataclass(frozen=True)
class SampleRun:
    """What :meth:`AxisBackend.run_samples` did.

    Attributes
    ----------
    completed : int
        Samples run to the end (read, controller step, write).
    last_reading : float
        Encoder reading of the last sample read, m (nan if none).
    reading_sum : float
        Sum of the readings of the completed samples, m.
    limit_exceeded : bool
        The run stopped because the following error of its last sample exceeded the limit.
    error : BackendError or None
        Raised by ``read``/``write`` at sample ``completed``; the run stopped there.
    """

    completed: int
    last_reading: float
    reading_sum: float
    limit_exceeded: bool = False
    error: BackendError | None = None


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

    def run_samples(self, t0: float, sample_time: float, references: np.ndarray,
                    controller_state: np.ndarray, controller_params: np.ndarray,
                    error_limit: float, record: np.ndarray | None = None) -> SampleRun:
        """Run consecutive closed-loop samples: per sample ``read``, controller, ``write``.

        Sample ``i`` is at ``t0 + i * sample_time`` with position reference
        ``references[i]`` (m); the controller is
        :func:`~piezoworm_ros.core.controller.controller_step` on the given state and
        parameter arrays (updated in place). The run stops after the first sample whose
        following error ``|reference - reading|`` exceeds ``error_limit`` (m; ``inf``:
        never), or at a :class:`BackendError` of ``read``/``write`` (returned, not raised).
        ``record``, if given (shape ``(5, >= len(references))``), receives per completed
        sample its reading (m), extender and clamp signals (V), the clamp amplifier's
        output voltage at the sample (V, before the sample's write) and the controller's
        clamp switch count after it.

        This is the live loop's hot path. The default calls :meth:`read` and
        :meth:`write` once per sample; a backend may override it with a faster
        equivalent (the simulated one runs the same sequence compiled).
        """
        total = 0.0
        reading = math.nan
        read, write = self.read, self.write
        for i in range(len(references)):
            t = t0 + i * sample_time
            try:
                reading = read(t)
                extender, clamp = controller_step(controller_state, controller_params,
                                                  references[i], reading)
                if record is not None:   # the clamp voltage at the sample, before the write
                    record[:, i] = (reading, extender, clamp, self.clamp_voltage(),
                                    controller_state[C_SWITCHES])
                write(t, extender, clamp)
            except BackendError as exc:
                return SampleRun(i, reading, total, error=exc)
            total += reading
            following_error = references[i] - reading
            if following_error > error_limit or following_error < -error_limit:
                return SampleRun(i + 1, reading, total, limit_exceeded=True)
        return SampleRun(len(references), reading, total)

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
        self._noise = np.zeros(_NOISE_BLOCK)
        self._noise_index = 0
        self._load = np.zeros(_NOISE_BLOCK)   # per-sample load force of run_samples, N
        self._out = np.zeros((7, _NOISE_BLOCK))  # run_samples' per-sample outputs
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
        controller = CompositeController(p.regulator, p.supervisor, p.sample_time)
        one = np.zeros(1)
        closed_loop_kernel(spare.state, spare.contact, spare.scalars, spare.phi, spare.g1b,
                           spare.g2b, spare.fq, spare.fu, spare.work, controller.state,
                           controller.params, self._resolution, one, one, one, math.inf,
                           *np.zeros((7, 1)))

    def _refill_noise(self) -> None:
        self._noise = self._rng.standard_normal(_NOISE_BLOCK) * self._noise_std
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

    def run_samples(self, t0: float, sample_time: float, references: np.ndarray,
                    controller_state: np.ndarray, controller_params: np.ndarray,
                    error_limit: float, record: np.ndarray | None = None) -> SampleRun:
        """As :meth:`AxisBackend.run_samples`, compiled (the same encoder noise, the same
        plant steps, the same result as the per-sample ``read``/``write``)."""
        if self._lifecycle != ACTIVE:
            return SampleRun(0, math.nan, 0.0, error=BackendError(
                f'read: backend is {self._lifecycle}, not active'))
        if self._injected is not None:
            return SampleRun(0, math.nan, 0.0, error=BackendError(self._injected))
        references = np.ascontiguousarray(references, dtype=float)
        n = references.shape[0]
        p = self.plant
        out = self._out
        done, total, reading = 0, 0.0, math.nan
        while done < n:
            if self._noise_index >= _NOISE_BLOCK:
                self._refill_noise()
            first = self._noise_index
            k = min(n - done, _NOISE_BLOCK - first)
            ran = closed_loop_kernel(
                p.state, p.contact, p.scalars, p.phi, p.g1b, p.g2b, p.fq, p.fu, p.work,
                controller_state, controller_params, self._resolution,
                references[done:done + k], self._noise[first:first + k], self._load[:k],
                float(error_limit), out[0], out[1], out[2], out[3], out[4], out[5], out[6])
            self._noise_index = first + ran
            if record is not None:
                record[0, done:done + ran] = out[1, :ran]
                record[1:3, done:done + ran] = out[3:5, :ran]
                record[3:5, done:done + ran] = out[5:7, :ran]
            done += ran
            total += float(out[1, :ran].sum())
            reading = float(out[1, ran - 1])
            self._last_clamp_signal = float(out[4, ran - 1])
            if abs(references[done - 1] - reading) > error_limit:
                return SampleRun(done, reading, total, limit_exceeded=True)
        return SampleRun(done, reading, total)

    # -- simulation only -------------------------------------------------------------
    def set_load_force(self, newtons: float) -> None:
        """External force on the slide (N) from the next sample on (fault tests)."""
        value = float(newtons)
        if not math.isfinite(value):
            raise BackendError(f'set_load_force: must be finite, got {value!r}')
        self._load_force = value
        self._load[:] = value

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
