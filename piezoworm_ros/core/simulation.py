"""
Closed-loop simulation of one axis and of the two-axis stage.

One sample at ``t_k``: the encoder reads the slide (quantised, with seeded white noise),
the composite controller computes the extender and clamp signals, and the plant advances
to ``t_{k+1}`` with those signals held (zero-order hold) through the slewing amplifiers.
The whole loop is compiled (numba), using the same :func:`controller_step` and
:func:`advance_sample` that the ROS node's live loop calls.

The two-axis stage bolts the upper axis (y) onto the lower axis' slide (x): the lower
slide carries the upper axis' mass (``carried_mass``). In the ideal model the axes are
orthogonal, so no other force couples them; each has its own controller and noise stream.

The lab model's effects (:mod:`~piezoworm_ros.core.model.lab_model`) enter here, around the
unchanged controller and plant step (:func:`lab_sample`): the extender signal passes the
hysteresis operator before the plant, the slide feels the disturbance force, the clamps'
change-over glitch (from the clamp voltage at the start of the sample, held over it) and,
on the stage, the other axis' coupling force (from its slide's acceleration over the
previous sample). With every effect off they add nothing: :class:`AxisSimulation` and
:class:`StageSimulation` then reproduce :func:`closed_loop_kernel` exactly.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import math
import time as _time

from numba import njit
import numpy as np
from piezoworm_ros.core.control.controller import C_SWITCHES, CompositeController, controller_step
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model import plant as _plant
from piezoworm_ros.core.model.hysteresis import pi_apply, pi_vectors
from piezoworm_ros.core.model.lab_model import BandLimitedDisturbance, glitch_force, glitch_vector
from piezoworm_ros.core.model.params import AxisParameters, PlantParameters
from piezoworm_ros.core.model.plant import advance_sample, PiezowormPlant, quantise

CLAMP_NC = 0
CLAMP_NU = 1
CLAMP_SWITCHING = 2

#: Mass the lower axis carries besides its own slide: the upper axis' slide and payload
#: (0.685 kg), its two clamps (0.09 kg) and an assumed actuator body plus adapter plate
#: (0.3 kg). The paper gives no figure; it is a parameter of :class:`StageSimulation`.
DEFAULT_CARRIED_MASS = 1.075


@dataclass
class AxisTrace:
    """Samples of one closed-loop run, one entry per sample (SI units)."""

    time: np.ndarray
    reference: np.ndarray
    position: np.ndarray
    measured: np.ndarray
    velocity: np.ndarray
    extender_signal: np.ndarray
    clamp_signal: np.ndarray
    clamp_voltage: np.ndarray
    engaged_clamp: np.ndarray
    switch_count: np.ndarray

    @property
    def error(self) -> np.ndarray:
        """Error seen by the controller and the nodes: reference minus encoder reading (m)."""
        return self.reference - self.measured

    @property
    def true_error(self) -> np.ndarray:
        """Error against the slide's true position: reference minus true position (m)."""
        return self.reference - self.position


def engaged_clamp(clamp_voltage: np.ndarray | float, nu_threshold: float,
                  nc_threshold: float) -> np.ndarray | int:
    """
    Which clamp holds at a clamp voltage: CLAMP_NU, CLAMP_NC or CLAMP_SWITCHING (both).

    Parameters
    ----------
    clamp_voltage : float or ndarray
        Clamp amplifier output(s) (V).
    nu_threshold, nc_threshold : float
        The clamps' gap thresholds (V).

    Returns
    -------
    int or ndarray
        An int for one float, an array (uint8) for an array of voltages.

    """
    if isinstance(clamp_voltage, float):   # one voltage (the live loop, every batch)
        if clamp_voltage >= nc_threshold:
            return CLAMP_NU
        return CLAMP_NC if clamp_voltage <= nu_threshold else CLAMP_SWITCHING
    v = np.asarray(clamp_voltage, dtype=float)
    out = np.full(v.shape, CLAMP_SWITCHING, dtype=np.uint8)
    out[v >= nc_threshold] = CLAMP_NU
    out[v <= nu_threshold] = CLAMP_NC
    return out


# The kernels below run without numba's reference counting (``_nrt=False``): they allocate
# nothing, and counting every array they hand on took as long as the arithmetic.
@njit(cache=True, _nrt=False)
def closed_loop_kernel(state, contact, scal, phi, g1b, g2b, fq, fu, work, cstate, cparams,
                       resolution, reference, noise, load, error_limit, out_position,
                       out_measured, out_velocity, out_extender, out_clamp, out_clamp_voltage,
                       out_switches):
    """
    Run closed-loop samples: encoder read, :func:`controller_step`, :func:`advance_sample`.

    One sample per ``reference`` value, with that sample's ``noise`` (m) and ``load`` (N);
    the ``out_*`` arrays (at least as long) receive each sample's values. The run stops
    after the first sample whose following error ``|reference - measured|`` exceeds
    ``error_limit`` (``inf``: never). Returns the number of samples run. Shared by
    :class:`AxisSimulation` and the simulated backend of the live loop
    (:meth:`~piezoworm_ros.core.backends.base.SimulatedBackend.run_samples`).
    """
    n = reference.shape[0]
    for i in range(n):
        out_position[i] = state[_plant.X_S]
        out_velocity[i] = state[_plant.V_S]
        out_clamp_voltage[i] = state[_plant.V_C_OUT]
        measured = quantise(state[_plant.X_S], noise[i], resolution)
        out_measured[i] = measured
        u_ext, u_clamp = controller_step(cstate, cparams, reference[i], measured)
        out_extender[i] = u_ext
        out_clamp[i] = u_clamp
        out_switches[i] = cstate[C_SWITCHES]
        advance_sample(state, contact, scal, phi, g1b, g2b, fq, fu, work, u_ext, u_clamp,
                       load[i])
        following_error = reference[i] - measured
        if following_error > error_limit or following_error < -error_limit:
            return i + 1
    return n


# Rows of the output matrix of the lab kernels.
(OUT_POSITION, OUT_MEASURED, OUT_VELOCITY, OUT_EXTENDER, OUT_CLAMP, OUT_CLAMP_VOLTAGE,
 OUT_SWITCHES) = range(7)
OUT_ROWS = 7
_OUT_NAMES = ('position', 'measured', 'velocity', 'extender_signal', 'clamp_signal',
              'clamp_voltage')


# Compiled into the kernels that run it rather than called (fifteen arguments a sample).
@njit(cache=True, inline='always')
def lab_sample(i, state, contact, scal, phi, g1b, g2b, fq, fu, work, cstate, cparams,
               resolution, reference, noise, force, hyst, plays, glitch, out):
    """
    One closed-loop sample with the lab effects; writes column ``i`` of ``out``.

    As one sample of :func:`closed_loop_kernel`, except that the extender signal passes
    the hysteresis operator (``hyst``, ``plays``) and the slide also feels ``force`` (N)
    plus the clamps' glitch force. Returns the following error ``reference - measured``.
    """
    out[OUT_POSITION, i] = state[_plant.X_S]
    out[OUT_VELOCITY, i] = state[_plant.V_S]
    out[OUT_CLAMP_VOLTAGE, i] = state[_plant.V_C_OUT]
    measured = quantise(state[_plant.X_S], noise, resolution)
    out[OUT_MEASURED, i] = measured
    u_ext, u_clamp = controller_step(cstate, cparams, reference, measured)
    out[OUT_EXTENDER, i] = u_ext
    out[OUT_CLAMP, i] = u_clamp
    out[OUT_SWITCHES, i] = cstate[C_SWITCHES]
    force = force + glitch_force(glitch, state[_plant.V_C_OUT])
    advance_sample(state, contact, scal, phi, g1b, g2b, fq, fu, work,
                   pi_apply(hyst, plays, u_ext), u_clamp, force)
    return reference - measured


@njit(cache=True, _nrt=False)
def lab_closed_loop_kernel(state, contact, scal, phi, g1b, g2b, fq, fu, work, cstate,
                           cparams, resolution, reference, noise, force, hyst, plays, glitch,
                           out):
    """Run one axis' samples with the lab effects (:func:`lab_sample`), into ``out``."""
    for i in range(reference.shape[0]):
        lab_sample(i, state, contact, scal, phi, g1b, g2b, fq, fu, work, cstate, cparams,
                   resolution, reference[i], noise[i], force[i], hyst, plays, glitch, out)


@njit(cache=True, _nrt=False)
def stage_closed_loop_kernel(px, py, cx, cy, resolution_x, resolution_y, ref_x, ref_y,
                             noise_x, noise_y, force_x, force_y, hyst_x, plays_x, hyst_y,
                             plays_y, glitch_x, glitch_y, coupling, previous_velocity,
                             out_x, out_y):
    """
    Run both axes of the stage sample by sample, coupled (:func:`lab_sample` each).

    ``px``/``py`` are the plants' (state, contact, scalars, phi, g1b, g2b, fq, fu, work)
    tuples and ``cx``/``cy`` the controllers' (state, params). Each slide gets the force
    ``-coupling * a_other``, ``a_other`` the other slide's mean acceleration over the
    previous sample (``previous_velocity`` holds the slides' velocities one sample back
    and is updated, so runs continue).
    """
    h = px[2][_plant.P_SAMPLE_TIME]
    for i in range(ref_x.shape[0]):
        vx, vy = px[0][_plant.V_S], py[0][_plant.V_S]
        ax = (vx - previous_velocity[0]) / h
        ay = (vy - previous_velocity[1]) / h
        previous_velocity[0], previous_velocity[1] = vx, vy
        lab_sample(i, px[0], px[1], px[2], px[3], px[4], px[5], px[6], px[7], px[8],
                   cx[0], cx[1], resolution_x, ref_x[i], noise_x[i],
                   force_x[i] - coupling * ay, hyst_x, plays_x, glitch_x, out_x)
        lab_sample(i, py[0], py[1], py[2], py[3], py[4], py[5], py[6], py[7], py[8],
                   cy[0], cy[1], resolution_y, ref_y[i], noise_y[i],
                   force_y[i] - coupling * ax, hyst_y, plays_y, glitch_y, out_y)


class AxisSimulation:
    """
    One axis under the composite controller, from rest at position 0.

    Parameters
    ----------
    params : AxisParameters, optional
        Everything about the axis; defaults are the paper's.
    seed : int
        Seed of the encoder-noise generator; equal seeds give equal runs.
    initial_position : float
        Slide position at start (m); the controller starts holding it.

    """

    def __init__(self, params: AxisParameters | None = None, seed: int = 0,
                 initial_position: float = 0.0) -> None:
        self.params = params if params is not None else AxisParameters()
        sup = self.params.supervisor
        self.controller = CompositeController(self.params.regulator, sup,
                                              self.params.sample_time)
        self.plant = PiezowormPlant(
            self.params.plant, self.params.amplifier, self.params.sample_time,
            extender_signal=sup.initial_extender_signal,
            clamp_signal=sup.signal_max if sup.start_on_nu else sup.signal_min)
        self.plant.reset(sup.initial_extender_signal,
                         sup.signal_max if sup.start_on_nu else sup.signal_min,
                         slide_position=initial_position)
        self.rng = np.random.default_rng(seed)
        self.sample_index = 0
        # lab effects (identity / zero when off); the hysteresis operator puts out the
        # initial signal unchanged, so the plant's start-up equilibrium holds
        hyst = self.params.hysteresis
        self.hysteresis, self.hysteresis_plays = pi_vectors(
            hyst.width, hyst.operators, sup.signal_max, sup.initial_extender_signal)
        self.glitch = glitch_vector(self.params.glitch, self.params.plant,
                                    self.params.amplifier)
        dist = self.params.disturbance
        self.disturbance = self.encoder_disturbance = None
        if dist.force_rms > 0.0:
            stream = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))
            self.disturbance = BandLimitedDisturbance(dist, self.params.sample_rate, stream,
                                                      dist.force_rms)
        if dist.displacement_rms > 0.0:
            stream = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2,)))
            self.encoder_disturbance = BandLimitedDisturbance(
                dist, self.params.sample_rate, stream, dist.displacement_rms)

    @property
    def sample_rate(self) -> float:
        """Sample rate (Hz)."""
        return self.params.sample_rate

    @property
    def sample_time(self) -> float:
        """Sample period (s)."""
        return self.params.sample_time

    @property
    def time(self) -> float:
        """Time of the next sample (s, simulated)."""
        return self.sample_index * self.params.sample_time

    def run(self, reference: np.ndarray, load_force: float | np.ndarray = 0.0) -> AxisTrace:
        """
        Run one sample per reference value (m), continuing from the current state.

        Parameters
        ----------
        reference : ndarray
            Position reference of each sample (m); must be finite.
        load_force : float or ndarray
            External force on the slide (N), constant or one value per sample.

        Returns
        -------
        AxisTrace
            The samples of this run.

        """
        reference, noise, force = self._inputs(reference, load_force)
        out = np.empty((OUT_ROWS, reference.shape[0]))
        p = self.plant
        lab_closed_loop_kernel(p.state, p.contact, p.scalars, p.phi, p.g1b, p.g2b, p.fq, p.fu,
                               p.work, self.controller.state, self.controller.params,
                               self.params.encoder.resolution, reference, noise, force,
                               self.hysteresis, self.hysteresis_plays, self.glitch, out)
        return self._trace(reference, out)

    def _inputs(self, reference: np.ndarray,
                load_force: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Check the reference; draw the run's encoder noise (m) and slide force (N) per sample."""
        reference = np.ascontiguousarray(reference, dtype=float).ravel()
        n = reference.shape[0]
        if not np.all(np.isfinite(reference)):
            raise ParameterError('reference: every sample must be finite')
        load = np.ascontiguousarray(np.broadcast_to(np.asarray(load_force, dtype=float), (n,)))
        if not np.all(np.isfinite(load)):
            raise ParameterError('load_force: must be finite')
        noise = self.rng.normal(0.0, 1.0, n) * self.params.encoder.noise_std
        if self.disturbance is not None:
            load = load + self.disturbance.sample(n)
        if self.encoder_disturbance is not None:
            noise = noise + self.encoder_disturbance.sample(n)
        return reference, noise, load

    def _trace(self, reference: np.ndarray, out: np.ndarray) -> AxisTrace:
        """Build the trace of a run from the kernel's output matrix; advances the sample clock."""
        n = reference.shape[0]
        times = (self.sample_index + np.arange(n)) * self.params.sample_time
        self.sample_index += n
        pp = self.params.plant
        columns = {name: out[row] for row, name in enumerate(_OUT_NAMES)}
        return AxisTrace(time=times, reference=reference,
                         engaged_clamp=engaged_clamp(out[OUT_CLAMP_VOLTAGE],
                                                     pp.nu_threshold_voltage,
                                                     pp.nc_threshold_voltage),
                         switch_count=out[OUT_SWITCHES].astype(np.int64), **columns)

    def _kernel_plant(self) -> tuple:
        p = self.plant
        return (p.state, p.contact, p.scalars, p.phi, p.g1b, p.g2b, p.fq, p.fu, p.work)


def lower_axis_plant(params: AxisParameters,
                     carried_mass: float = DEFAULT_CARRIED_MASS) -> PlantParameters:
    """
    Return the lower axis' plant: its slide also carries the upper axis.

    The ROS nodes get the same through the parameter ``plant.slide_mass`` of axis x.

    Parameters
    ----------
    params : AxisParameters
        The lower axis as if alone.
    carried_mass : float
        Mass of the upper axis on the lower slide (kg, >= 0).

    Returns
    -------
    PlantParameters
        ``params.plant`` with the slide mass increased by ``carried_mass``.

    """
    if not np.isfinite(carried_mass) or carried_mass < 0.0:
        raise ParameterError(f'carried_mass: must be finite and >= 0, got {carried_mass!r}')
    return dataclasses.replace(params.plant, slide_mass=params.plant.slide_mass + carried_mass)


class StageSimulation:
    """
    The two-axis stage: axis y rides on the slide of axis x.

    Parameters
    ----------
    params_x, params_y : AxisParameters, optional
        The axes as if alone; the lower axis' slide mass is increased by ``carried_mass``.
    seed : int
        Seed; the axes use independent noise streams derived from it.
    carried_mass : float
        Mass of the upper axis that the lower slide carries (kg).

    """

    def __init__(self, params_x: AxisParameters | None = None,
                 params_y: AxisParameters | None = None, seed: int = 0,
                 carried_mass: float = DEFAULT_CARRIED_MASS) -> None:
        params_x = params_x if params_x is not None else AxisParameters()
        params_y = params_y if params_y is not None else AxisParameters()
        lower_plant = lower_axis_plant(params_x, carried_mass)
        seeds = np.random.SeedSequence(seed).spawn(2)
        self.x = AxisSimulation(dataclasses.replace(params_x, plant=lower_plant),
                                seed=int(seeds[0].generate_state(1)[0]))
        self.y = AxisSimulation(params_y, seed=int(seeds[1].generate_state(1)[0]))
        self.coupling = stage_coupling(params_y)
        self.previous_velocity = np.array([self.x.plant.slide_velocity,
                                           self.y.plant.slide_velocity])

    def run(self, reference_x: np.ndarray,
            reference_y: np.ndarray) -> tuple[AxisTrace, AxisTrace]:
        """
        Run both axes over their references, coupled, continuing from the current state.

        Parameters
        ----------
        reference_x, reference_y : ndarray
            Position reference of each axis (m), one value per sample, same length.

        Returns
        -------
        trace_x, trace_y : AxisTrace
            The samples of this run.

        """
        if np.shape(reference_x) != np.shape(reference_y):
            raise ParameterError('reference_x and reference_y must have the same length')
        ref_x, noise_x, force_x = self.x._inputs(reference_x, 0.0)
        ref_y, noise_y, force_y = self.y._inputs(reference_y, 0.0)
        out_x = np.empty((OUT_ROWS, ref_x.shape[0]))
        out_y = np.empty((OUT_ROWS, ref_y.shape[0]))
        stage_closed_loop_kernel(
            self.x._kernel_plant(), self.y._kernel_plant(),
            (self.x.controller.state, self.x.controller.params),
            (self.y.controller.state, self.y.controller.params),
            self.x.params.encoder.resolution, self.y.params.encoder.resolution,
            ref_x, ref_y, noise_x, noise_y, force_x, force_y,
            self.x.hysteresis, self.x.hysteresis_plays, self.y.hysteresis,
            self.y.hysteresis_plays, self.x.glitch, self.y.glitch, self.coupling,
            self.previous_velocity, out_x, out_y)
        return self.x._trace(ref_x, out_x), self.y._trace(ref_y, out_y)


def stage_coupling(params_y: AxisParameters) -> float:
    """
    Coupling coefficient of the stacked axes, ``m_y sin(angle)`` (kg).

    ``m_y`` is the upper axis' slide mass and ``angle`` its ``coupling.non_orthogonality``:
    the off-diagonal term of the stage's mass matrix, the same both ways.

    Parameters
    ----------
    params_y : AxisParameters
        The upper axis.

    Returns
    -------
    float
        The coefficient (kg).

    """
    return params_y.plant.slide_mass * math.sin(params_y.coupling.non_orthogonality)


def measure_realtime_factor(params: AxisParameters | None = None, seconds: float = 2.0,
                            repeats: int = 5, clock=_time.perf_counter) -> float:
    """
    Measure simulated seconds per clock second for one axis tracking a 1 Hz, 20 um sine.

    The run includes clamp switches (the expensive events); compilation is excluded.
    ``seconds`` of simulation are split into ``repeats`` consecutive runs and the median
    speed is returned, so that one burst of load from another process on a shared machine
    does not decide the figure.

    Parameters
    ----------
    params : AxisParameters, optional
        The axis (defaults: the paper's).
    seconds : float
        Simulated time in all (s, > 0).
    repeats : int
        Runs it is split into (>= 1).
    clock : callable
        Time source (s); ``time.thread_time`` counts only this thread's CPU time.

    Returns
    -------
    float
        Median of the runs' simulated seconds per clock second.

    """
    if repeats < 1 or not seconds > 0:
        raise ParameterError('measure_realtime_factor: seconds > 0 and repeats >= 1 needed')
    sim = AxisSimulation(params)
    n = max(1, int(round(seconds * sim.sample_rate / repeats)))
    sim.run(np.zeros(10))  # compile / warm up
    factors = []
    for r in range(repeats):
        t = (sim.sample_index + np.arange(n)) * sim.sample_time
        reference = 20e-6 * (1.0 - np.cos(2.0 * np.pi * t))
        start = clock()
        sim.run(reference)
        factors.append(n * sim.sample_time / max(clock() - start, 1e-9))
    return float(np.median(factors))
