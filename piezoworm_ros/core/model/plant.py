"""
Nonlinear lumped model of one piezoworm actuator and its slide (eqs. 1-7).

State ``q = [x_NU, v_NU, x_NC, v_NC, x_s, v_s]`` (m, m/s): the two clamp masses on their
return flexures, and the slide (with payload). The extender piezostack couples the clamps
(eq. 4); each clamp touches the slide through stick/slip friction (eqs. 5-6) whose capacity
follows the common clamp voltage (eq. 7).

Integration scheme
------------------
The model is piecewise linear: in each *contact mode* (each clamp either stuck to the slide
or slipping against it with a Coulomb force ``sign(v_rel) F_max``) the dynamics are
``q' = A q + B u(t)`` with ``u = [V_EXT, F_slip_NU, F_slip_NC, F_L]``. Inside one sample the
amplifier outputs are piecewise linear in time (zero-order-hold command, current-limited
slew), so ``u`` is affine between known break points (end of a slew, clamp voltage crossing
a gap threshold). Each affine piece is integrated *exactly* with the matrix exponential of
the augmented system (tables precomputed for step lengths ``h / 2**j``), which is immune to
the stiffness of the kHz flexure modes. Contact changes are events: a stuck clamp whose
required friction force exceeds its capacity starts to slip; a slipping clamp whose
relative velocity reaches zero sticks if the capacity suffices (or slips the other way).
Events are checked every ``h / 8`` and located by bisection on the binary step ladder down
to ``h / 2**22`` (24 ps at 10 kHz); amplifier break points are rounded to ``h / 2**12``
(24 ns at 10 kHz; a shorter slew counts as a step). Those two roundings are the only
approximations; the reference integration in :mod:`reference_model` bounds their effect.

``stick_velocity`` (the paper's v_0) is the relative speed below which a clamp that gets
capacity (at a threshold crossing) is taken as already stuck; the velocities are then
merged conserving momentum.

The hot loop is compiled with numba; :class:`PiezowormPlant` wraps it for Python callers.

"""

from __future__ import annotations

import functools
import math

from numba import njit
import numpy as np
from piezoworm_ros.core.model.params import AmplifierParameters, PlantParameters
import scipy.linalg

# Contact of one clamp.
SLIP = 0
STUCK = 1

# Indices into the plant state vector (float64[8]).
X_NU, V_NU, X_NC, V_NC, X_S, V_S, V_EXT_OUT, V_C_OUT = range(8)
# Indices into the contact vector (int64[4]).
CONTACT_NU, CONTACT_NC, SIGMA_NU, SIGMA_NC = range(4)
# Indices into the scalar parameter vector (float64[...]).
(P_SAMPLE_TIME, P_EXT_SLEW, P_CLAMP_SLEW, P_MAX_OUT, P_NU_SLOPE, P_NC_SLOPE,
 P_NU_THRESHOLD, P_NC_THRESHOLD, P_M_NU, P_M_NC, P_M_S, P_STICK_VELOCITY, P_FORCE_TOL,
 P_AMP_GAIN) = range(14)
N_SCALARS = 14

SUBSTEP_LEVEL = 3          # events are checked every h / 2**3
FINEST_LEVEL = 22          # and located to h / 2**22
N_LEVELS = FINEST_LEVEL + 1
BREAK_LEVEL = 12           # amplifier break points are rounded to h / 2**12 (24 ns)
BREAK_TICKS = 1 << (FINEST_LEVEL - BREAK_LEVEL)
WORK_SIZE = 32             # scratch of advance_sample
N_INPUTS = 4               # V_EXT (piezo volts), slip force NU, slip force NC, load force


def mode_index(nu_contact: int, nc_contact: int) -> int:
    """
    Index of a contact mode in the tables (0: both slip ... 3: both stuck).

    Parameters
    ----------
    nu_contact, nc_contact : int
        ``STUCK`` or ``SLIP`` for each clamp.

    Returns
    -------
    int
        ``nu_contact + 2 nc_contact``.

    """
    return nu_contact + 2 * nc_contact


def contact_mode_matrices(plant: PlantParameters, nu_contact: int,
                          nc_contact: int) -> tuple[np.ndarray, np.ndarray,
                                                    np.ndarray, np.ndarray]:
    """
    Linear dynamics of one contact mode.

    Parameters
    ----------
    plant : PlantParameters
        Model parameters.
    nu_contact, nc_contact : int
        ``STUCK`` or ``SLIP`` for each clamp.

    Returns
    -------
    A : ndarray (6, 6)
        State matrix of ``q' = A q + B u``.
    B : ndarray (6, 4)
        Input matrix for ``u = [V_EXT, F_slip_NU, F_slip_NC, F_L]``.
    Fq, Fu : ndarray (2, 6), (2, 4)
        Friction forces ``[F_NU, F_NC] = Fq q + Fu u`` (for a slipping clamp this
        returns its slip force input; for a stuck one the force the contact must carry).

    """
    p = plant
    alpha = p.extender_force_per_volt
    kp = p.extender_stiffness
    # Unknowns y = [a_NU, a_NC, a_s, F_NU, F_NC]; E y = Gq q + Gu u.
    E = np.zeros((5, 5))
    Gq = np.zeros((5, 6))
    Gu = np.zeros((5, N_INPUTS))
    # eq. (1): m_NU a_NU + F_NU = alpha V - kp (x_NU - x_NC) - c_NU v_NU - k_NU x_NU
    E[0, 0], E[0, 3] = p.nu_clamp_mass, 1.0
    Gq[0, X_NU] = -kp - p.nu_flexure_stiffness
    Gq[0, X_NC] = kp
    Gq[0, V_NU] = -p.nu_flexure_damping
    Gu[0, 0] = alpha
    # eq. (2): m_NC a_NC + F_NC = -alpha V + kp (x_NU - x_NC) - c_NC v_NC - k_NC x_NC
    E[1, 1], E[1, 4] = p.nc_clamp_mass, 1.0
    Gq[1, X_NU] = kp
    Gq[1, X_NC] = -kp - p.nc_flexure_stiffness
    Gq[1, V_NC] = -p.nc_flexure_damping
    Gu[1, 0] = -alpha
    # eq. (3): m_s a_s - F_NU - F_NC = F_L
    E[2, 2], E[2, 3], E[2, 4] = p.slide_mass, -1.0, -1.0
    Gu[2, 3] = 1.0
    # contact rows: stuck -> a_clamp = a_s; slipping -> F = slip force input
    for row, contact, accel_col, force_col, slip_input in (
            (3, nu_contact, 0, 3, 1), (4, nc_contact, 1, 4, 2)):
        if contact == STUCK:
            E[row, accel_col], E[row, 2] = 1.0, -1.0
        else:
            E[row, force_col] = 1.0
            Gu[row, slip_input] = 1.0
    Yq = np.linalg.solve(E, Gq)
    Yu = np.linalg.solve(E, Gu)
    A = np.zeros((6, 6))
    B = np.zeros((6, N_INPUTS))
    for pos, vel, accel_row in ((X_NU, V_NU, 0), (X_NC, V_NC, 1), (X_S, V_S, 2)):
        A[pos, vel] = 1.0
        A[vel] = Yq[accel_row]
        B[vel] = Yu[accel_row]
    return A, B, Yq[3:5].copy(), Yu[3:5].copy()


def build_tables(plant: PlantParameters, sample_time: float) -> dict[str, np.ndarray]:
    """
    Precompute the exact step tables of every contact mode.

    For mode ``m`` and level ``j`` (step ``d = sample_time / 2**j``) the tables give
    ``q(d) = PHI q(0) + G1B u0 + G2B u1`` for an input ``u(t) = u0 + u1 t``. The three
    matrices are stored transposed, column by column (``phi[m, j, k, r] = PHI[r, k]``):
    the kernel adds one state or input component's contribution to all six rows at once,
    and a column is then contiguous.

    Parameters
    ----------
    plant : PlantParameters
        Model parameters.
    sample_time : float
        Sample period ``h`` (s).

    Returns
    -------
    dict of str to ndarray
        ``phi`` (mode, level, 6, 6), ``g1b``, ``g2b`` (mode, level, 4, 6), each transposed,
        and the friction maps ``fq``, ``fu`` (mode, ...) of :func:`contact_mode_matrices`.

    """
    phi = np.zeros((4, N_LEVELS, 6, 6))
    g1b = np.zeros((4, N_LEVELS, N_INPUTS, 6))
    g2b = np.zeros((4, N_LEVELS, N_INPUTS, 6))
    fq = np.zeros((4, 2, 6))
    fu = np.zeros((4, 2, N_INPUTS))
    n = 6 + 2 * N_INPUTS
    for nu_contact in (SLIP, STUCK):
        for nc_contact in (SLIP, STUCK):
            m = mode_index(nu_contact, nc_contact)
            A, B, Fq, Fu = contact_mode_matrices(plant, nu_contact, nc_contact)
            fq[m], fu[m] = Fq, Fu
            aug = np.zeros((n, n))
            aug[:6, :6] = A
            aug[:6, 6:6 + N_INPUTS] = B
            aug[6:6 + N_INPUTS, 6 + N_INPUTS:] = np.eye(N_INPUTS)
            for j in range(N_LEVELS):
                e = scipy.linalg.expm(aug * (sample_time / 2.0 ** j))
                phi[m, j] = e[:6, :6].T
                g1b[m, j] = e[:6, 6:6 + N_INPUTS].T
                g2b[m, j] = e[:6, 6 + N_INPUTS:].T
    return {'phi': phi, 'g1b': g1b, 'g2b': g2b, 'fq': fq, 'fu': fu}


@functools.lru_cache(maxsize=16)
def _tables(plant: PlantParameters, sample_time: float) -> dict[str, np.ndarray]:
    # 92 matrix exponentials take about 0.1 s: once per parameter set and process (a device
    # builds a channel's plant again whenever a host configures it; warm-ups build spares)
    return build_tables(plant, sample_time)


def scalar_vector(plant: PlantParameters, amplifier: AmplifierParameters,
                  sample_time: float) -> np.ndarray:
    """
    Pack the scalars the compiled kernel needs.

    Parameters
    ----------
    plant : PlantParameters
        Model parameters.
    amplifier : AmplifierParameters
        Gain, saturation and slew of the amplifiers.
    sample_time : float
        Sample period (s).

    Returns
    -------
    ndarray
        ``float64[N_SCALARS]``, indexed by the ``P_*`` constants.

    """
    s = np.zeros(N_SCALARS)
    s[P_SAMPLE_TIME] = sample_time
    s[P_EXT_SLEW] = amplifier.extender_slew_rate
    s[P_CLAMP_SLEW] = amplifier.clamp_slew_rate
    s[P_MAX_OUT] = amplifier.max_output_voltage
    s[P_NU_SLOPE] = plant.nu_friction_slope
    s[P_NC_SLOPE] = plant.nc_friction_slope
    s[P_NU_THRESHOLD] = plant.nu_threshold_voltage
    s[P_NC_THRESHOLD] = plant.nc_threshold_voltage
    s[P_M_NU] = plant.nu_clamp_mass
    s[P_M_NC] = plant.nc_clamp_mass
    s[P_M_S] = plant.slide_mass
    s[P_STICK_VELOCITY] = plant.stick_velocity
    s[P_FORCE_TOL] = 1e-9
    s[P_AMP_GAIN] = amplifier.gain
    return s


# ----------------------------------------------------------------------------- kernel

@njit(cache=True, inline='always')
def _capacity(scal, clamp_voltage):
    """Friction capacities (F_NUmax, F_NCmax) at a clamp voltage, eq. (7)."""
    nu = scal[P_NU_SLOPE] * (clamp_voltage - scal[P_NU_THRESHOLD])
    nc = scal[P_NC_SLOPE] * (clamp_voltage - scal[P_NC_THRESHOLD])
    return max(nu, 0.0), max(nc, 0.0)


@njit(cache=True, inline='always')
def _merge_velocities(q, contact, scal, clamp):
    """Stick ``clamp`` (0 NU, 1 NC) to the slide, conserving the group's momentum."""
    masses = (scal[P_M_NU], scal[P_M_NC])
    vel = (V_NU, V_NC)
    group_mass = scal[P_M_S]
    momentum = scal[P_M_S] * q[V_S]
    for i in range(2):
        if i == clamp or contact[CONTACT_NU + i] == STUCK:
            group_mass += masses[i]
            momentum += masses[i] * q[vel[i]]
    v = momentum / group_mass
    q[V_S] = v
    for i in range(2):
        if i == clamp or contact[CONTACT_NU + i] == STUCK:
            q[vel[i]] = v


@njit(cache=True, inline='always')
def _friction(q, contact, fq, fu, v_ext, slip_nu, slip_nc, load):
    """Friction forces (F_NU, F_NC) in the current mode for state q and the inputs."""
    m = contact[CONTACT_NU] + 2 * contact[CONTACT_NC]
    out_nu = fu[m, 0, 0] * v_ext + fu[m, 0, 1] * slip_nu + fu[m, 0, 2] * slip_nc \
        + fu[m, 0, 3] * load
    out_nc = fu[m, 1, 0] * v_ext + fu[m, 1, 1] * slip_nu + fu[m, 1, 2] * slip_nc \
        + fu[m, 1, 3] * load
    for k in range(6):
        out_nu += fq[m, 0, k] * q[k]
        out_nc += fq[m, 1, k] * q[k]
    return out_nu, out_nc


# Without reference counting, as advance_sample below (it allocates nothing).
@njit(cache=True, _nrt=False)
def _resolve(q, contact, scal, fq, fu, v_ext, cap_nu, cap_nc, load):
    """Make the contact mode consistent with state, inputs and capacities (at one instant)."""
    caps = (cap_nu, cap_nc)
    vel = (V_NU, V_NC)
    for _ in range(6):
        changed = False
        for i in range(2):
            if contact[CONTACT_NU + i] != SLIP or caps[i] <= 0.0:
                continue
            v_rel = q[vel[i]] - q[V_S]
            if abs(v_rel) > scal[P_STICK_VELOCITY]:
                # Coulomb slip: the force opposes the relative velocity
                contact[SIGMA_NU + i] = 1 if v_rel > 0.0 else -1
            else:
                # a slipping clamp with capacity at (near) zero relative speed tries to stick
                # only the velocities change in the trial (a copy would allocate)
                saved = (q[V_NU], q[V_NC], q[V_S])
                contact[CONTACT_NU + i] = STUCK
                _merge_velocities(q, contact, scal, i)
                f = _friction(q, contact, fq, fu, v_ext, contact[SIGMA_NU] * cap_nu,
                              contact[SIGMA_NC] * cap_nc, load)
                if abs(f[i]) <= caps[i] + scal[P_FORCE_TOL]:
                    changed = True
                else:
                    # cannot hold: slip in the direction the contact force pushes
                    contact[CONTACT_NU + i] = SLIP
                    contact[SIGMA_NU + i] = 1 if f[i] > 0.0 else -1
                    q[V_NU], q[V_NC], q[V_S] = saved
                    if v_rel * contact[SIGMA_NU + i] < 0.0:
                        # remove the tiny opposite slip so the event test starts clean
                        _merge_velocities(q, contact, scal, i)
        # A stuck clamp that would need more than its capacity lets go.
        f = _friction(q, contact, fq, fu, v_ext, contact[SIGMA_NU] * cap_nu,
                      contact[SIGMA_NC] * cap_nc, load)
        worst = -1
        worst_excess = scal[P_FORCE_TOL]
        for i in range(2):
            if contact[CONTACT_NU + i] == STUCK:
                # a clamp with no capacity is open, whatever force it would carry
                excess = abs(f[i]) - caps[i] if caps[i] > 0.0 else math.inf
                if excess > worst_excess:
                    worst, worst_excess = i, excess
        if worst >= 0:
            contact[CONTACT_NU + worst] = SLIP
            contact[SIGMA_NU + worst] = 1 if f[worst] > 0.0 else -1
            changed = True
        if not changed:
            return


@njit(cache=True, inline='always')
def _mode_holds(q, contact, tol, fq, fu, v_ext, cap_nu, cap_nc, load):
    """
    Tell whether :func:`_resolve` would leave the contact mode and the state as they are.

    It would when no slipping clamp has capacity and every stuck clamp has capacity for
    the force it carries (within ``tol``), the forces summed as :func:`_friction` sums
    them. This test runs at the start of every piece, twice a sample, and is compiled in;
    :func:`_resolve`, a call with its loop of trials, is made only when the mode may change.
    """
    m = contact[CONTACT_NU] + 2 * contact[CONTACT_NC]
    slip_nu = contact[SIGMA_NU] * cap_nu
    slip_nc = contact[SIGMA_NC] * cap_nc
    for i in range(2):
        cap = cap_nu if i == 0 else cap_nc
        if contact[CONTACT_NU + i] == SLIP:
            if cap > 0.0:
                return False
            continue
        if cap <= 0.0:
            return False
        f = fu[m, i, 0] * v_ext + fu[m, i, 1] * slip_nu + fu[m, i, 2] * slip_nc \
            + fu[m, i, 3] * load
        for k in range(6):
            f += fq[m, i, k] * q[k]
        if abs(f) - cap > tol:
            return False
    return True


@njit(cache=True, inline='always')
def _capacities(nu_slope, nu_threshold, nc_slope, nc_threshold, clamp_voltage):
    """:func:`_capacity` from its scalars (no array crosses into the hot loop)."""
    nu = nu_slope * (clamp_voltage - nu_threshold)
    nc = nc_slope * (clamp_voltage - nc_threshold)
    return max(nu, 0.0), max(nc, 0.0)


@njit(cache=True, inline='always')
def _integrate_piece(state, contact, scal, phi, g1b, g2b, fq, fu, work, ticks,
                     v_ext0, v_ext_rate, v_c0, v_c_rate, load):
    """
    Integrate over ``ticks`` finest steps with affine amplifier outputs (one piece).

    The slide state is stepped in place in ``state[:6]``; ``work[:6]`` holds each trial
    step. A step of level ``j`` in mode ``m`` with the input ``u0 + u1 t`` gives row
    ``r`` of the new state as the sum, in this order, of ``PHI[r, k] q[k]`` (k = 0..5),
    ``G1B[r, k] u0[k] + G2B[r, k] u1[k]`` (k = 0..2) and ``G1B[r, 3] load``; the end of
    each step is checked for a contact change (a stuck clamp's force beyond its capacity,
    a slipping clamp's relative velocity reversed). The sums are the ones this
    integrator has always made, term for term and in the same order, so its results are
    the same to the last bit; what it saves is work: inputs that are exact zeros are
    left out, capacities are computed once per piece without a clamp slew, a force only
    for a stuck clamp (in the common modes one clamp is open), and no helper is called
    inside the loop.
    """
    h = scal[P_SAMPLE_TIME]
    tol = scal[P_FORCE_TOL]
    nu_slope, nu_threshold = scal[P_NU_SLOPE], scal[P_NU_THRESHOLD]
    nc_slope, nc_threshold = scal[P_NC_SLOPE], scal[P_NC_THRESHOLD]
    finest = h / 2.0 ** FINEST_LEVEL
    substep_ticks = 1 << (FINEST_LEVEL - SUBSTEP_LEVEL)
    ramp_clamp = v_c_rate != 0.0
    ramp = ramp_clamp or v_ext_rate != 0.0
    cap_nu0, cap_nc0 = _capacities(nu_slope, nu_threshold, nc_slope, nc_threshold, v_c0)
    cap_nu1, cap_nc1 = cap_nu0, cap_nc0
    b0 = b1 = b2 = 0.0
    t = 0.0
    remaining = ticks
    # while an event is being located, steps stay at the level that last saw it
    coarsest = SUBSTEP_LEVEL
    ignore_event = False
    while remaining > 0:
        # largest power-of-two step that fits the remaining piece and the check period
        # (not below the coarsest level allowed), from the exponent of the span: a
        # search from the finest level costs more than the step itself
        level = coarsest
        if remaining < substep_ticks:
            level = max(coarsest, FINEST_LEVEL + 1 - math.frexp(float(remaining))[1])
        while True:
            n_ticks = 1 << (FINEST_LEVEL - level)
            dt = n_ticks * finest
            m = contact[CONTACT_NU] + 2 * contact[CONTACT_NC]
            sigma_nu = contact[SIGMA_NU]
            sigma_nc = contact[SIGMA_NC]
            if ramp_clamp:
                cap_nu0, cap_nc0 = _capacities(nu_slope, nu_threshold, nc_slope,
                                               nc_threshold, v_c0 + v_c_rate * t)
                cap_nu1, cap_nc1 = _capacities(nu_slope, nu_threshold, nc_slope,
                                               nc_threshold, v_c0 + v_c_rate * (t + dt))
            v_ext_end = v_ext0 + v_ext_rate * (t + dt)
            a0 = v_ext0 + v_ext_rate * t
            a1 = sigma_nu * cap_nu0
            a2 = sigma_nc * cap_nc0
            if ramp:
                b0 = (v_ext_end - a0) / dt
                b1 = (sigma_nu * cap_nu1 - a1) / dt
                b2 = (sigma_nc * cap_nc1 - a2) / dt
            # the step, one column at a time into six sums (each row's terms in the
            # order above; the tables hold the matrices column by column)
            s0 = s1 = s2 = s3 = s4 = s5 = 0.0
            for k in range(6):
                x = state[k]
                s0 += phi[m, level, k, 0] * x
                s1 += phi[m, level, k, 1] * x
                s2 += phi[m, level, k, 2] * x
                s3 += phi[m, level, k, 3] * x
                s4 += phi[m, level, k, 4] * x
                s5 += phi[m, level, k, 5] * x
            # the inputs' columns; a term whose input is an exact zero is left out, as
            # adding it would not change a bit (``x + 0.0 == x``): without a slew the
            # ramp terms are zeros, an open clamp's slip force is, and most loads are
            for k in range(3):
                x = a0 if k == 0 else (a1 if k == 1 else a2)
                y = b0 if k == 0 else (b1 if k == 1 else b2)
                if y != 0.0:
                    s0 += g1b[m, level, k, 0] * x + g2b[m, level, k, 0] * y
                    s1 += g1b[m, level, k, 1] * x + g2b[m, level, k, 1] * y
                    s2 += g1b[m, level, k, 2] * x + g2b[m, level, k, 2] * y
                    s3 += g1b[m, level, k, 3] * x + g2b[m, level, k, 3] * y
                    s4 += g1b[m, level, k, 4] * x + g2b[m, level, k, 4] * y
                    s5 += g1b[m, level, k, 5] * x + g2b[m, level, k, 5] * y
                elif x != 0.0:
                    s0 += g1b[m, level, k, 0] * x
                    s1 += g1b[m, level, k, 1] * x
                    s2 += g1b[m, level, k, 2] * x
                    s3 += g1b[m, level, k, 3] * x
                    s4 += g1b[m, level, k, 4] * x
                    s5 += g1b[m, level, k, 5] * x
            if load != 0.0:
                s0 += g1b[m, level, 3, 0] * load
                s1 += g1b[m, level, 3, 1] * load
                s2 += g1b[m, level, 3, 2] * load
                s3 += g1b[m, level, 3, 3] * load
                s4 += g1b[m, level, 3, 4] * load
                s5 += g1b[m, level, 3, 5] * load
            work[0], work[1], work[2], work[3], work[4], work[5] = s0, s1, s2, s3, s4, s5
            # is the contact mode still valid at the end of the step?
            broken = False
            if not ignore_event:
                slip_nu = sigma_nu * cap_nu1
                slip_nc = sigma_nc * cap_nc1
                for i in range(2):
                    cap = cap_nu1 if i == 0 else cap_nc1
                    if contact[CONTACT_NU + i] == STUCK:
                        f = fu[m, i, 0] * v_ext_end + fu[m, i, 1] * slip_nu \
                            + fu[m, i, 2] * slip_nc + fu[m, i, 3] * load
                        for k in range(6):
                            f += fq[m, i, k] * work[k]
                        broken = abs(f) > cap + tol
                    elif cap > 0.0:
                        v_rel = work[V_NU + 2 * i] - work[V_S]
                        broken = v_rel * contact[SIGMA_NU + i] < 0.0
                    if broken:
                        break
            if not broken:
                ignore_event = False
                break
            if level == FINEST_LEVEL:
                # event located to one finest step: accept, then change mode
                for k in range(6):
                    state[k] = work[k]
                t += dt
                remaining -= n_ticks
                nu_before, nc_before = contact[CONTACT_NU], contact[CONTACT_NC]
                sigma_before = contact[SIGMA_NU] + 2 * contact[SIGMA_NC]
                _resolve(state, contact, scal, fq, fu, v_ext_end, cap_nu1, cap_nc1, load)
                # an event the mode logic does not act on (a force within the
                # tolerance band) must not stall the integration: step over it once
                ignore_event = (nu_before == contact[CONTACT_NU]
                                and nc_before == contact[CONTACT_NC]
                                and sigma_before == contact[SIGMA_NU] + 2 * contact[SIGMA_NC])
                n_ticks = 0
                coarsest = SUBSTEP_LEVEL
                break
            level += 1
            coarsest = level
        if n_ticks > 0:
            for k in range(6):
                state[k] = work[k]
            t += dt
            remaining -= n_ticks


@njit(cache=True, inline='always')
def _slew(v0, target, rate):
    """Return (rate, duration) of the slew from v0 towards target."""
    if target > v0:
        return rate, (target - v0) / rate
    if target < v0:
        return -rate, (v0 - target) / rate
    return 0.0, 0.0


# Without numba's reference counting (``_nrt=False``): it allocates nothing, and the atomic
# count updates for the arrays it is handed took as long as its arithmetic.
@njit(cache=True, _nrt=False)
def advance_sample(state, contact, scal, phi, g1b, g2b, fq, fu, work,
                   extender_signal, clamp_signal, load):
    """
    Advance the plant by one sample with zero-order-hold control signals (volts).

    ``state`` and ``contact`` are updated in place; ``work`` is scratch (float64[32]).
    """
    h = scal[P_SAMPLE_TIME]
    gain = scal[P_AMP_GAIN]
    vmax = scal[P_MAX_OUT]
    ext_target = min(max(extender_signal * gain, 0.0), vmax)
    clamp_target = min(max(clamp_signal * gain, 0.0), vmax)
    ve0 = state[V_EXT_OUT]
    vc0 = state[V_C_OUT]
    ve_rate, ve_time = _slew(ve0, ext_target, scal[P_EXT_SLEW])
    vc_rate, vc_time = _slew(vc0, clamp_target, scal[P_CLAMP_SLEW])
    # break points inside (0, h): slew ends and clamp-voltage threshold crossings
    points = work[24:30]
    n = 0
    if 0.0 < ve_time < h:
        points[n] = ve_time
        n += 1
    if 0.0 < vc_time < h:
        points[n] = vc_time
        n += 1
    if vc_rate != 0.0:
        for threshold in (scal[P_NU_THRESHOLD], scal[P_NC_THRESHOLD]):
            tc = (threshold - vc0) / vc_rate
            if 0.0 < tc < min(vc_time, h):
                points[n] = tc
                n += 1
    points[n] = h
    n += 1
    for a in range(1, n):           # insertion sort of at most five break points
        b = a
        while b > 0 and points[b - 1] > points[b]:
            points[b - 1], points[b] = points[b], points[b - 1]
            b -= 1
    bounds = points
    finest = h / 2.0 ** FINEST_LEVEL
    total_ticks = 1 << FINEST_LEVEL
    done_ticks = 0
    t_start = 0.0
    for b in range(n):
        end_ticks = min(total_ticks,
                        int(round(bounds[b] / (finest * BREAK_TICKS))) * BREAK_TICKS)
        ticks = end_ticks - done_ticks
        t_end = bounds[b]
        if ticks <= 0:
            # a piece shorter than the tick grid: its ramp counts as instantaneous
            t_start = t_end
            continue
        # amplifier outputs at the start of this piece and their slopes inside it
        ve_a = ve0 + ve_rate * min(t_start, ve_time)
        vc_a = vc0 + vc_rate * min(t_start, vc_time)
        t_mid = 0.5 * (t_start + t_end)   # break points are rounded to a grid
        ve_r = ve_rate if t_mid < ve_time else 0.0
        vc_r = vc_rate if t_mid < vc_time else 0.0
        cap_nu, cap_nc = _capacity(scal, vc_a)
        if not _mode_holds(state, contact, scal[P_FORCE_TOL], fq, fu, ve_a, cap_nu, cap_nc,
                           load):
            _resolve(state, contact, scal, fq, fu, ve_a, cap_nu, cap_nc, load)
        _integrate_piece(state, contact, scal, phi, g1b, g2b, fq, fu, work, ticks,
                         ve_a, ve_r, vc_a, vc_r, load)
        done_ticks = end_ticks
        t_start = t_end
    state[V_EXT_OUT] = ext_target if ve_time <= h else ve0 + ve_rate * h
    state[V_C_OUT] = clamp_target if vc_time <= h else vc0 + vc_rate * h


@njit(cache=True, inline='always')
def quantise(position, noise, resolution):
    """Read the encoder: position plus noise, rounded to the encoder resolution."""
    return resolution * np.floor((position + noise) / resolution + 0.5)


# ----------------------------------------------------------------------------- wrapper

class PiezowormPlant:
    """
    One actuator, its two amplifiers and its slide, stepped one sample at a time.

    Parameters
    ----------
    plant : PlantParameters
        Model parameters.
    amplifier : AmplifierParameters
        Gain, saturation and slew of the amplifiers.
    sample_time : float
        Sample period (s); control signals are held over each sample.
    extender_signal, clamp_signal : float
        Initial amplifier outputs in signal volts (0-10); the plant starts at rest in
        the equilibrium these voltages give with the clamps they engage.

    """

    def __init__(self, plant: PlantParameters, amplifier: AmplifierParameters,
                 sample_time: float, extender_signal: float = 5.0,
                 clamp_signal: float = 10.0) -> None:
        self.parameters = plant
        self.amplifier = amplifier
        self.sample_time = float(sample_time)
        tables = {k: v.copy() for k, v in _tables(plant, self.sample_time).items()}
        self.phi, self.g1b, self.g2b = tables['phi'], tables['g1b'], tables['g2b']
        self.fq, self.fu = tables['fq'], tables['fu']
        self.scalars = scalar_vector(plant, amplifier, self.sample_time)
        self.state = np.zeros(8)
        self.contact = np.zeros(4, dtype=np.int64)
        self.work = np.zeros(WORK_SIZE)
        self.reset(extender_signal, clamp_signal)

    def reset(self, extender_signal: float = 5.0, clamp_signal: float = 10.0,
              slide_position: float = 0.0) -> None:
        """
        Put the plant at rest in its static equilibrium for the given signals.

        Parameters
        ----------
        extender_signal, clamp_signal : float
            Amplifier inputs (signal volts, 0-10) held at rest.
        slide_position : float
            Slide position (m).

        """
        p = self.parameters
        v_ext = float(np.clip(extender_signal * self.amplifier.gain, 0.0,
                              self.amplifier.max_output_voltage))
        v_c = float(np.clip(clamp_signal * self.amplifier.gain, 0.0,
                            self.amplifier.max_output_voltage))
        # static equilibrium of the clamps with no friction force: k x_NU = F_p, k x_NC = -F_p
        alpha, kp = p.extender_force_per_volt, p.extender_stiffness
        knu, knc = p.nu_flexure_stiffness, p.nc_flexure_stiffness
        m = np.array([[knu + kp, -kp], [-kp, knc + kp]])
        x_nu, x_nc = np.linalg.solve(m, [alpha * v_ext, -alpha * v_ext])
        self.state[:] = [x_nu, 0.0, x_nc, 0.0, slide_position, 0.0, v_ext, v_c]
        cap_nu, cap_nc = p.nu_capacity(v_c), p.nc_capacity(v_c)
        self.contact[:] = [STUCK if cap_nu > 0 else SLIP, STUCK if cap_nc > 0 else SLIP, 1, 1]
        _resolve(self.state, self.contact, self.scalars, self.fq, self.fu, v_ext,
                 cap_nu, cap_nc, 0.0)

    def step(self, extender_signal: float, clamp_signal: float, load_force: float = 0.0) -> None:
        """
        Advance one sample with the signals held.

        Parameters
        ----------
        extender_signal, clamp_signal : float
            Amplifier inputs for the sample (signal volts).
        load_force : float
            External force on the slide (N).

        """
        advance_sample(self.state, self.contact, self.scalars, self.phi, self.g1b, self.g2b,
                       self.fq, self.fu, self.work, float(extender_signal), float(clamp_signal),
                       float(load_force))

    @property
    def slide_position(self) -> float:
        """Slide position (m)."""
        return float(self.state[X_S])

    @property
    def slide_velocity(self) -> float:
        """Slide velocity (m/s)."""
        return float(self.state[V_S])

    @property
    def clamp_voltage(self) -> float:
        """Voltage at the common clamp amplifier output (V)."""
        return float(self.state[V_C_OUT])

    @property
    def extender_voltage(self) -> float:
        """Voltage at the extender amplifier output (V)."""
        return float(self.state[V_EXT_OUT])
