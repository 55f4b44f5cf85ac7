"""
The simulated backend: the core's plant behind the backend interface.

ROS-free. :class:`SimulatedBackend` drives :class:`~piezoworm_ros.core.model.plant.PiezowormPlant`:
each ``write`` advances the plant by exactly one sample with the written signals held;
``read`` returns the slide position with seeded white noise, quantised to the encoder
resolution. Its settings are the axis model itself (:class:`AxisParameters`).

The loop asks it for its fast path
(:class:`~piezoworm_ros.core.backends.sample_batch.SampleBatches`):
:meth:`SimulatedBackend.run_samples` runs a batch of closed-loop samples compiled, with
the same encoder noise, plant steps and result as per-sample ``read``/``write``.

The simulated scale has an encoder index mark
(:class:`~piezoworm_ros.core.model.index_mark.IndexMark` at ``sim.index_position``, by default
:data:`~piezoworm_ros.core.model.index_mark.DEFAULT_INDEX_POSITION`
as on the emulated device), latched when the true slide crosses it, so that an axis on the
simulation can be homed: :meth:`SimulatedBackend.set_zero` then shifts every position read
(and every reference the fast path compares with them) by the new zero.
"""

from __future__ import annotations

import math

import numpy as np
from piezoworm_ros.core.backends.base import (ACTIVE, AxisBackend, BackendParameter, BackendStatus,
                                              HookResult, Reading)
from piezoworm_ros.core.backends.sample_batch import SampleRun
from piezoworm_ros.core.control.controller import CompositeController
from piezoworm_ros.core.errors import BackendError
from piezoworm_ros.core.model.index_mark import DEFAULT_INDEX_POSITION, IndexMark
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.model.plant import PiezowormPlant, quantise
from piezoworm_ros.core.simulation import closed_loop_kernel

_NOISE_BLOCK = 4096


class SimulatedBackend(AxisBackend):
    """
    The core's plant as a backend: each ``write`` advances it by one sample.

    Settings: :class:`AxisParameters` (the plant, amplifiers and encoder it simulates);
    node parameters ``sim.seed`` (startup) and ``sim.load_force`` (live).

    Parameters
    ----------
    params : AxisParameters, optional
        If given, the backend is configured with them at once.
    seed : int
        Seed of the encoder-noise generator (numpy ``default_rng``).
    initial_position : float
        Slide position at configure (m).
    load_force : float
        External force on the slide (N).
    index_position : float
        Position of the encoder index mark on the slide's scale (m).

    """

    settings_type = AxisParameters
    parameters = {
        'seed': BackendParameter(0, 'seed of the simulated encoder noise'),
        'load_force': BackendParameter(0.0, 'simulated external force on the slide',
                                       -1000.0, 1000.0, live=True, unit='N'),
        'index_position': BackendParameter(
            DEFAULT_INDEX_POSITION, 'where the simulated encoder index mark is, from the '
            "slide's start position (homing finds it)", -1.0, 1.0, unit='m'),
    }

    @classmethod
    def create(cls, values: dict, axis: str = '') -> 'SimulatedBackend':
        """Create the backend from ``sim.*`` (see :meth:`AxisBackend.create`)."""
        return cls(seed=int(values.get('seed', 0)),
                   load_force=float(values.get('load_force', 0.0)),
                   index_position=float(values.get('index_position', DEFAULT_INDEX_POSITION)))

    @classmethod
    def settings_from(cls, values: dict, axis_parameters: AxisParameters) -> AxisParameters:
        """Return the axis model: the simulated plant is the axis model."""
        return axis_parameters

    def __init__(self, params: AxisParameters | None = None, seed: int = 0,
                 initial_position: float = 0.0, load_force: float = 0.0,
                 index_position: float = DEFAULT_INDEX_POSITION,
                 limit_switches: tuple[float, float] = (-math.inf, math.inf)) -> None:
        super().__init__()
        self.index_position_on_scale = float(index_position)
        #: Where the end-of-travel switches are on the slide's scale (low, high), m.
        self.limit_positions = (float(limit_switches[0]), float(limit_switches[1]))
        self.mark = IndexMark(self.index_position_on_scale)
        #: The axis' zero on the slide's scale, m (set by homing): reading = slide - zero.
        self.zero = 0.0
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
        self.set_load_force(load_force)
        if params is not None:
            self.configure(params)

    @property
    def params(self) -> AxisParameters:
        """Axis model of the last ``configure``."""
        return self.settings

    def _on_configure(self, params: AxisParameters, sample_rate: float | None) -> HookResult:
        if sample_rate is not None and sample_rate != params.sample_rate:
            return HookResult.failure(f'sample rate {sample_rate:g} Hz differs from the '
                                      f"model's {params.sample_rate:g} Hz")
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
        self.mark = IndexMark(self.index_position_on_scale, self._resolution)
        self.zero = 0.0
        self._rng = np.random.default_rng(self.seed)
        self._refill_noise()
        return HookResult.success()

    def _on_setting(self, key: str, value) -> HookResult:
        try:
            self.set_load_force(value)   # the only live setting
        except BackendError as exc:
            return HookResult.failure(str(exc))
        return HookResult.success()

    def warm_up(self) -> None:
        """Compile the plant kernel and the encoder model on copies of the state."""
        if self._settings is None:
            return
        p = self._settings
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

    def _on_deactivate(self) -> HookResult:
        # Fail-safe: clamp signal 0 V (the NC clamp holds), extender held. The plant is
        # not advanced while inactive (no time passes for it).
        return HookResult.success()

    def _on_clear_error(self) -> None:
        self._injected = None
        self._status = BackendStatus()

    def _read(self, t: float) -> Reading:
        if self._injected is not None:
            raise BackendError(self._injected)
        i = self._noise_index
        if i >= _NOISE_BLOCK:
            self._refill_noise()
            i = 0
        self._noise_index = i + 1
        return Reading(quantise(self.plant.slide_position, self._noise[i], self._resolution)
                       - self.zero, 0, self.plant.clamp_voltage)

    def _write(self, t: float, extender_signal: float, clamp_signal: float) -> None:
        if self._injected is not None:
            raise BackendError(self._injected)
        before = self.plant.slide_position
        self.plant.step(extender_signal, clamp_signal, self._load_force)
        self.mark.update(before, self.plant.slide_position)

    def run_samples(self, t0: float, sample_time: float, references: np.ndarray,
                    controller_state: np.ndarray, controller_params: np.ndarray,
                    error_limit: float, record: np.ndarray | None = None) -> SampleRun:
        """
        Run ``run_samples_per_sample`` (:mod:`sample_batch`), compiled.

        The same encoder noise, the same plant steps, the same result.

        Parameters
        ----------
        t0 : float
            Time of the first sample (s).
        sample_time : float
            Sample period (s).
        references : ndarray
            Reference of each sample (m, in the current frame).
        controller_state, controller_params : ndarray
            The controller's vectors (:func:`controller_step`); the state is updated.
        error_limit : float
            Following error that ends the run after its sample (m).
        record : ndarray, optional
            Receives per completed sample the rows of ``RECORD_ROWS`` (sample_batch).

        Returns
        -------
        SampleRun
            Samples run, last reading, sum of the readings, and why it stopped early.

        """
        if self._lifecycle != ACTIVE:
            return SampleRun(0, math.nan, 0.0, error=BackendError(
                f'read: backend is {self._lifecycle}, not active'))
        if self._injected is not None:
            return SampleRun(0, math.nan, 0.0, error=BackendError(self._injected))
        zero = self.zero
        # the kernel works on the slide's scale; readings and references are zero-relative
        references = np.ascontiguousarray(references, dtype=float)
        if zero != 0.0:
            references = references + zero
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
            if not self.mark.latched:   # the true slide went over [min, max] of the run
                path = out[0, :ran]
                end = p.slide_position
                self.mark.update(min(float(path.min()), end), max(float(path.max()), end))
            if record is not None:
                record[0, done:done + ran] = out[1, :ran] - zero
                record[1:3, done:done + ran] = out[3:5, :ran]
                record[3:5, done:done + ran] = out[5:7, :ran]
            done += ran
            total += float(out[1, :ran].sum()) - ran * zero
            reading = float(out[1, ran - 1]) - zero
            self._last_clamp_signal = float(out[4, ran - 1])
            self._last_extender_signal = float(out[3, ran - 1])
            if abs(references[done - 1] - zero - reading) > error_limit:
                return SampleRun(done, reading, total, limit_exceeded=True)
        return SampleRun(done, reading, total)

    @property
    def limit_switches(self) -> tuple[bool, bool]:
        """(negative, positive): the true slide at or beyond a switch's position."""
        if self.plant is None:
            return False, False
        x = self.true_position
        low, high = self.limit_positions
        return x <= low, x >= high

    # -- homing ----------------------------------------------------------------------
    @property
    def index_latched(self) -> bool:
        """Whether the true slide crossed the index mark since :meth:`rearm_index` or configure."""
        return self.mark.latched

    @property
    def index_position(self) -> float:
        """Where the mark latched, m, in the current frame (nan if it did not)."""
        if not self.mark.latched:
            return math.nan
        return self.mark.count * self.mark.resolution - self.zero

    def rearm_index(self) -> None:
        """Forget the latch: the next crossing of the mark latches."""
        self.mark.rearm()

    def set_zero(self, zero: float) -> None:
        """Make ``zero`` (m, in the current frame) the axis' zero."""
        value = float(zero)
        if not math.isfinite(value):
            raise BackendError(f'set_zero: must be finite, got {value!r}')
        self.zero += value

    # -- simulation only -------------------------------------------------------------
    def set_load_force(self, newtons: float) -> None:
        """
        Set the external force on the slide from the next sample on (fault tests).

        Parameters
        ----------
        newtons : float
            The force (N), finite.

        """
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
