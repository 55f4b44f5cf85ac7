"""
Composite controller of one axis: supervisory clamp switching plus regulatory control.

Regulatory controller, eq. (10)
    ``u[k] = -a1 u[k-1] - a2 u[k-2] + s K (e[k] + b1 e[k-1] + b2 e[k-2])`` with ``s = +1``
    while the NU clamp is engaged and ``s = -1`` on the NC clamp (C_NC = -C_NU). Both
    regulators see the same error and output history every sample, so nothing is
    re-initialised at a switch. The output is the extender signal, saturated to the
    current switching limits: the history holds the saturated value (anti-windup).

Supervisory controller, eq. (8)
    Switch clamps when ``u[k-1]`` sits at the upper limit and ``e s > 0``, or at the lower
    limit and ``e s < 0``. Hysteresis (the rule this package uses): a switch at the
    upper limit moves that limit to ``widened_upper`` (default 10 V) until the extender
    signal falls below ``upper_limit - restore_margin`` (default 8 - 1 = 7 V); the lower
    limit likewise (to 0 V until above 3 V). The switch commands the clamp signal to
    10 V (NU) or 0 V (NC); the amplifier slews it.

Two options go beyond the paper (both off by default, on in :func:`improved_parameters`):
``feedforward_gain`` adds ``s * feedforward_gain * (r[k] - r[k-1])`` to the extender signal
(the inverse of the plant's DC gain cancels the lag the integrator needs to follow a moving
reference; a change faster than ``feedforward_max_speed`` is a step and gets none), and
``switch_hold_time`` holds the extender signal after a switch for as long as the clamps
take to change over (both grip then; anything the regulator does in that time only
strains the extender and comes back as the switching glitch).

Two more parts make the switching-aware controller (:func:`switching_aware_parameters`;
both off by default): ``inverse_hysteresis_width`` passes the extender signal through the
exact inverse of a Prandtl-Ishlinskii model of the extender's hysteresis
(:mod:`~piezoworm_ros.core.model.hysteresis`) so the regulator sees a linear plant, and
``glitch_learning_gain`` learns, from the axis' own errors, one feedforward sequence of
extender signal per kind of clamp switch (to NU or to NC, at the upper or the lower limit)
over ``glitch_window`` from the end of the switch's hold: after every switch of a kind its
sequence moves by ``gain * s * e`` (``e`` the error ``GLITCH_LEAD`` samples later, less
``GLITCH_FORGETTING`` of the old value), to learn the repeatable part of the change-over
error over a few dozen switches. On the lab model it does not lower the error at switches
(docs/lab_model.md), so the switching-aware controller leaves it off.

The step is compiled with numba (:func:`controller_step`), so the closed-loop simulation
and the ROS node's live loop run the very same code. :class:`CompositeController` wraps
it for Python callers.
"""

from __future__ import annotations

import dataclasses

from numba import njit
import numpy as np
from piezoworm_ros.core.control.linearise import dc_gain, discrete_plant_tf
from piezoworm_ros.core.model.hysteresis import pi_inverse, pi_vectors
from piezoworm_ros.core.model.params import (AxisParameters, RegulatorParameters,
                                             SupervisorParameters)

# Controller state vector: this header (float64[18]), then the learnt change-over
# feedforward (GLITCH_KINDS sequences of K_GLITCH_SAMPLES values), then the plays of the
# inverse hysteresis model.
(C_U1, C_U2, C_E1, C_E2, C_SIGN, C_UPPER, C_LOWER, C_CLAMP, C_SWITCHES, C_FROZEN,
 C_FEEDFORWARD, C_REF1, C_HOLD, C_STARTED, C_SINCE_SWITCH, C_SWITCH_KIND, C_COMMAND,
 C_SPARE) = range(18)
N_CONTROLLER_STATE = 18
# Controller parameter vector: this header (float64[17]), then the inverse hysteresis
# model's parameter vector (piezoworm_ros.core.model.hysteresis).
(K_GAIN, K_B1, K_B2, K_A1, K_A2, K_LOWER, K_UPPER, K_WIDE_LOWER, K_WIDE_UPPER, K_MARGIN,
 K_SIGNAL_MIN, K_SIGNAL_MAX, K_FEEDFORWARD, K_HOLD_SAMPLES, K_FEEDFORWARD_MAX_STEP,
 K_GLITCH_LEARN, K_GLITCH_SAMPLES) = range(17)
N_CONTROLLER_PARAMS = 17
#: Kinds of clamp switch with a change-over feedforward of their own: (to NU or to NC) x
#: (at the upper or the lower limit).
GLITCH_KINDS = 4
#: The error a change-over feedforward value shapes shows this many samples later (the
#: zero-order hold plus the extender's response).
GLITCH_LEAD = 2
#: Each learning update first forgets this fraction of the value it updates, so noise
#: and switches unlike the others cannot accumulate (the Q filter of the learning law).
GLITCH_FORGETTING = 0.05


def controller_vectors(regulator: RegulatorParameters, supervisor: SupervisorParameters,
                       sample_time: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """
    Return (parameter vector, initial state vector) for :func:`controller_step`.

    Parameters
    ----------
    regulator : RegulatorParameters
        Coefficients of eq. (10) and the feedforward options.
    supervisor : SupervisorParameters
        Switching limits of eq. (8) and the switching options.
    sample_time : float
        Sample period (s): turns the times and speeds into samples.

    Returns
    -------
    k, c : ndarray
        The parameter vector (``K_*``) and the initial state (``C_*``).

    """
    hyst_k, hyst_plays = pi_vectors(regulator.inverse_hysteresis_width,
                                    regulator.inverse_hysteresis_operators,
                                    supervisor.signal_max, supervisor.initial_extender_signal)
    glitch_samples = 0
    if supervisor.glitch_learning_gain > 0.0:
        glitch_samples = int(np.ceil(supervisor.glitch_window / sample_time - 1e-9))
    k = np.zeros(N_CONTROLLER_PARAMS + hyst_k.size)
    k[N_CONTROLLER_PARAMS:] = hyst_k
    k[K_GLITCH_LEARN] = supervisor.glitch_learning_gain
    k[K_GLITCH_SAMPLES] = glitch_samples
    k[K_FEEDFORWARD] = regulator.feedforward_gain
    k[K_FEEDFORWARD_MAX_STEP] = regulator.feedforward_max_speed * sample_time
    k[K_HOLD_SAMPLES] = float(np.ceil(supervisor.switch_hold_time / sample_time - 1e-9))
    k[K_GAIN] = regulator.gain
    k[K_B1], k[K_B2] = regulator.numerator_1, regulator.numerator_2
    k[K_A1], k[K_A2] = regulator.denominator_1, regulator.denominator_2
    k[K_LOWER], k[K_UPPER] = supervisor.lower_limit, supervisor.upper_limit
    k[K_WIDE_LOWER], k[K_WIDE_UPPER] = supervisor.widened_lower, supervisor.widened_upper
    k[K_MARGIN] = supervisor.restore_margin
    k[K_SIGNAL_MIN], k[K_SIGNAL_MAX] = supervisor.signal_min, supervisor.signal_max
    tables = GLITCH_KINDS * glitch_samples
    c = np.zeros(N_CONTROLLER_STATE + tables + hyst_plays.size)
    c[N_CONTROLLER_STATE + tables:] = hyst_plays
    c[C_SINCE_SWITCH] = glitch_samples   # no switch yet: no change-over feedforward
    c[C_U1] = c[C_U2] = c[C_COMMAND] = supervisor.initial_extender_signal
    c[C_SIGN] = 1.0 if supervisor.start_on_nu else -1.0
    c[C_UPPER], c[C_LOWER] = supervisor.upper_limit, supervisor.lower_limit
    c[C_CLAMP] = supervisor.signal_max if supervisor.start_on_nu else supervisor.signal_min
    return k, c


# Without reference counting, as the plant's advance_sample (it allocates nothing).
@njit(cache=True, _nrt=False)
def controller_step(c, k, reference, measured):
    """
    One sample of the composite controller; returns (extender_signal, clamp_signal).

    ``c`` (state) is updated in place. A frozen controller (``c[C_FROZEN] != 0``) holds
    its last extender signal and puts out the clamp signal stored in ``c[C_CLAMP]``.
    """
    if c[C_FROZEN] != 0.0:
        return c[C_COMMAND], c[C_CLAMP]
    e = reference - measured
    s = c[C_SIGN]
    u_prev = c[C_U1]
    reference_step = reference - c[C_REF1] if c[C_STARTED] != 0.0 else 0.0
    if abs(reference_step) > k[K_FEEDFORWARD_MAX_STEP]:
        reference_step = 0.0   # a step, not a trajectory: the regulator alone handles it
    c[C_REF1] = reference
    c[C_STARTED] = 1.0
    if c[C_HOLD] > 0.0:
        # clamps changing over: hold the extender, keep the error history current
        c[C_HOLD] -= 1.0
        c[C_E2] = c[C_E1]
        c[C_E1] = e
        return _command(c, k, u_prev, e), c[C_CLAMP]
    # supervisor, eq. (8)
    if u_prev >= c[C_UPPER] and e * s > 0.0:
        s = -s
        c[C_UPPER] = k[K_WIDE_UPPER]
        c[C_SWITCHES] += 1.0
        c[C_HOLD] = k[K_HOLD_SAMPLES]
        _start_changeover(c, k, s, 1.0)
    elif u_prev <= c[C_LOWER] and e * s < 0.0:
        s = -s
        c[C_LOWER] = k[K_WIDE_LOWER]
        c[C_SWITCHES] += 1.0
        c[C_HOLD] = k[K_HOLD_SAMPLES]
        _start_changeover(c, k, s, 0.0)
    c[C_SIGN] = s
    c[C_CLAMP] = k[K_SIGNAL_MAX] if s > 0.0 else k[K_SIGNAL_MIN]
    # hysteresis: restore a widened limit once the signal is back inside by the margin
    if c[C_UPPER] > k[K_UPPER] and u_prev < k[K_UPPER] - k[K_MARGIN]:
        c[C_UPPER] = k[K_UPPER]
    if c[C_LOWER] < k[K_LOWER] and u_prev > k[K_LOWER] + k[K_MARGIN]:
        c[C_LOWER] = k[K_LOWER]
    # regulator, eq. (10), on its own output history (the applied signal minus the
    # feedforward accumulated so far), then the feedforward of the reference change
    feedforward = c[C_FEEDFORWARD] + s * k[K_FEEDFORWARD] * reference_step
    u_reg1 = c[C_U1] - c[C_FEEDFORWARD]
    u_reg2 = c[C_U2] - c[C_FEEDFORWARD]
    u_reg = (-k[K_A1] * u_reg1 - k[K_A2] * u_reg2
             + s * k[K_GAIN] * (e + k[K_B1] * c[C_E1] + k[K_B2] * c[C_E2]))
    u = min(max(u_reg + feedforward, c[C_LOWER]), c[C_UPPER])
    c[C_FEEDFORWARD] = feedforward
    c[C_U2] = c[C_U1]
    c[C_U1] = u
    c[C_E2] = c[C_E1]
    c[C_E1] = e
    return _command(c, k, u, e), c[C_CLAMP]


@njit(cache=True, inline='always')
def _start_changeover(c, k, new_sign, at_upper):
    """
    Start the change-over feedforward of the switch just commanded.

    It starts when the hold through the change-over ends: until the clamps have changed
    over, the extender still moves the slide through the old clamp, with the other sign.
    """
    c[C_SINCE_SWITCH] = -k[K_HOLD_SAMPLES]
    c[C_SWITCH_KIND] = 2.0 * (new_sign > 0.0) + at_upper


@njit(cache=True, inline='always')
def _command(c, k, u, e):
    """
    Return the extender command for the regulator's signal ``u``.

    That is ``u`` plus the learnt change-over feedforward, through the inverse hysteresis
    model (both identity when off).
    """
    samples = k[K_GLITCH_SAMPLES]
    out = u
    if c[C_SINCE_SWITCH] < 0.0:
        c[C_SINCE_SWITCH] += 1.0
    elif c[C_SINCE_SWITCH] < samples:
        j = int(c[C_SINCE_SWITCH])
        base = N_CONTROLLER_STATE + int(c[C_SWITCH_KIND] * samples)
        if j >= GLITCH_LEAD:
            # this error shows the feedforward applied GLITCH_LEAD samples ago
            i = base + j - GLITCH_LEAD
            c[i] = (1.0 - GLITCH_FORGETTING) * c[i] + k[K_GLITCH_LEARN] * c[C_SIGN] * e
        out = min(max(u + c[base + j], k[K_SIGNAL_MIN]), k[K_SIGNAL_MAX])
        c[C_SINCE_SWITCH] += 1.0
    if k[N_CONTROLLER_PARAMS] != 0.0:
        plays = c[N_CONTROLLER_STATE + int(GLITCH_KINDS * samples):]
        out = pi_inverse(k[N_CONTROLLER_PARAMS:], plays, c[C_COMMAND], out)
        out = min(max(out, k[K_SIGNAL_MIN]), k[K_SIGNAL_MAX])
    c[C_COMMAND] = out
    return out


class CompositeController:
    """
    The paper's composite controller for one axis, stepped once per sample.

    Parameters
    ----------
    regulator : RegulatorParameters
        Coefficients of eq. (10).
    supervisor : SupervisorParameters
        Switching limits of eq. (8) and their hysteresis.
    sample_time : float
        Sample period (s).

    """

    def __init__(self, regulator: RegulatorParameters | None = None,
                 supervisor: SupervisorParameters | None = None,
                 sample_time: float = 1e-4) -> None:
        self.regulator = regulator or RegulatorParameters()
        self.supervisor = supervisor or SupervisorParameters()
        self.sample_time = sample_time
        self.params, self.state = controller_vectors(self.regulator, self.supervisor,
                                                     sample_time)

    def step(self, reference: float, measured: float) -> tuple[float, float]:
        """
        Run one sample of the controller.

        Parameters
        ----------
        reference, measured : float
            Reference and encoder reading (m).

        Returns
        -------
        extender_signal, clamp_signal : float
            The signals to apply (V).

        """
        return controller_step(self.state, self.params, float(reference), float(measured))

    def reset(self) -> None:
        """Return to the start-up state (initial limits, clamp and extender signal)."""
        self.params, self.state[:] = controller_vectors(self.regulator, self.supervisor,
                                                        self.sample_time)

    def freeze(self, clamp_signal: float | None = None) -> None:
        """
        Hold the extender signal and put out a fixed clamp signal.

        Parameters
        ----------
        clamp_signal : float, optional
            Clamp signal to put out (V); None keeps the current one.

        """
        if clamp_signal is not None:
            self.state[C_CLAMP] = clamp_signal
        self.state[C_FROZEN] = 1.0

    def resume(self, reference: float, measured: float) -> None:
        """
        Leave the frozen state without a jump: the regulator history restarts at rest.

        The error history is set to the current error so the next step applies no
        derivative kick, and the regulator continues on the clamp that holds now (the
        clamp signal is not switched, so a fault's fail-safe NC clamp stays engaged).

        Parameters
        ----------
        reference, measured : float
            Reference and encoder reading now (m).

        """
        error = float(reference) - float(measured)
        self.state[C_E1] = self.state[C_E2] = error
        self.state[C_REF1] = float(reference)
        self.state[C_HOLD] = 0.0
        self.state[C_U2] = self.state[C_U1]
        middle = 0.5 * (self.supervisor.signal_min + self.supervisor.signal_max)
        self.state[C_SIGN] = 1.0 if self.state[C_CLAMP] >= middle else -1.0
        self.state[C_FROZEN] = 0.0

    def shift_frame(self, offset: float) -> None:
        """
        Move the zero: positions are now ``old + offset`` (m).

        The reference history follows, so the next step sees no reference step.

        Parameters
        ----------
        offset : float
            The shift of the zero (m).

        """
        self.state[C_REF1] += float(offset)

    def take_over(self, old: 'CompositeController', reference: float,
                  measured: float) -> None:
        """
        Continue where ``old`` is (its signals, clamp, switch count), without a jump.

        For new coefficients at run time: the extender and clamp signals and the switch
        count carry over, the regulator history restarts at rest as in :meth:`resume`,
        and a frozen ``old`` stays frozen.

        Parameters
        ----------
        old : CompositeController
            The controller this one replaces.
        reference, measured : float
            Reference and encoder reading now (m).

        """
        self.state[C_U1] = self.state[C_U2] = old.state[C_U1]
        self.state[C_COMMAND] = old.state[C_COMMAND]
        self.state[C_CLAMP] = old.state[C_CLAMP]
        if old.state.shape == self.state.shape:
            # the same switching-aware layout: keep what was learnt and the model's plays
            self.state[N_CONTROLLER_STATE:] = old.state[N_CONTROLLER_STATE:]
        self.state[C_SWITCHES] = old.state[C_SWITCHES]
        self.resume(reference, measured)
        if old.frozen:
            self.freeze()

    @property
    def frozen(self) -> bool:
        """Whether the controller holds its outputs."""
        return bool(self.state[C_FROZEN])

    @property
    def extender_signal(self) -> float:
        """Last extender signal put out (V)."""
        return float(self.state[C_COMMAND])

    @property
    def clamp_signal(self) -> float:
        """Commanded clamp signal (V)."""
        return float(self.state[C_CLAMP])

    @property
    def nu_engaged(self) -> bool:
        """Whether the regulator acts through the NU clamp."""
        return bool(self.state[C_SIGN] > 0)

    @property
    def switch_count(self) -> int:
        """Clamp switches commanded since start-up."""
        return int(self.state[C_SWITCHES])


def improved_parameters(params: AxisParameters) -> AxisParameters:
    """
    Return the paper's controller plus feedforward and a hold through each clamp switch.

    The feedforward gain is the inverse of the linear plant's DC gain (from the plant
    parameters); the hold lasts one full clamp swing of the clamp amplifier.

    Parameters
    ----------
    params : AxisParameters
        The axis with the paper's controller.

    Returns
    -------
    AxisParameters
        ``params`` with ``regulator.feedforward_gain`` and ``supervisor.switch_hold_time``
        set.

    """
    num, den = discrete_plant_tf(params.plant, params.amplifier.gain, params.sample_time)
    metres_per_volt = dc_gain(num, den) * 1e-6
    regulator = dataclasses.replace(params.regulator, feedforward_gain=1.0 / metres_per_volt)
    supervisor = dataclasses.replace(params.supervisor,
                                     switch_hold_time=params.amplifier.clamp_switch_time)
    return dataclasses.replace(params, regulator=regulator, supervisor=supervisor)


# ------------------------------------------------------------ switching-aware control

#: Extender signal learnt per switch, as a fraction of the inverse plant DC gain times
#: the error (docs/lab_model.md).
GLITCH_LEARNING_FRACTION = 0.1
#: Fraction of the identified hysteresis width the controller inverts (docs/lab_model.md:
#: the whole width speeds the small-signal loop up to a limit cycle that slows the 1 um
#: step's settling).
INVERSE_HYSTERESIS_FRACTION = 0.5


def switching_aware_parameters(params: AxisParameters, inverse_hysteresis: bool = True,
                               glitch_learning: bool = False,
                               improved: bool = True) -> AxisParameters:
    """
    Build the switching-aware controller for ``params``' plant, each part switchable.

    Parameters
    ----------
    params : AxisParameters
        The axis (its plant, hysteresis and controller).
    inverse_hysteresis : bool
        Invert ``INVERSE_HYSTERESIS_FRACTION`` of the extender's hysteresis as
        feedforward, the model identified as the plant's own (``hysteresis``; nothing to
        invert on the ideal model).
    glitch_learning : bool
        Learn the change-over feedforward of each kind of switch from the axis' errors
        (off by default: on ``lab`` it did not lower the error at switches, see
        docs/lab_model.md).
    improved : bool
        Start from :func:`improved_parameters` (reference feedforward and the hold through
        each change-over).

    """
    out = improved_parameters(params) if improved else params
    regulator, supervisor = out.regulator, out.supervisor
    if inverse_hysteresis:
        regulator = dataclasses.replace(
            regulator,
            inverse_hysteresis_width=INVERSE_HYSTERESIS_FRACTION * params.hysteresis.width,
            inverse_hysteresis_operators=params.hysteresis.operators)
    if glitch_learning:
        num, den = discrete_plant_tf(params.plant, params.amplifier.gain, params.sample_time)
        volts_per_metre = 1.0 / (dc_gain(num, den) * 1e-6)
        supervisor = dataclasses.replace(
            supervisor, glitch_learning_gain=GLITCH_LEARNING_FRACTION * volts_per_metre)
    return dataclasses.replace(out, regulator=regulator, supervisor=supervisor)
