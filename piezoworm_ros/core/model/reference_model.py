"""
High-accuracy reference integration of the plant, to check the fast integrator.

The same hybrid model as :mod:`piezoworm_ros.core.model.plant` (same contact-mode matrices and
the same mode logic, :func:`~piezoworm_ros.core.model.plant._resolve`), integrated instead with
``scipy.integrate.solve_ivp`` (Radau, tight tolerances) with its own event location, and
with the amplifier break points at their exact times (the fast integrator rounds them to
``h / 2**12``). Given the control signals that a closed-loop run produced, replaying them
open loop through both integrators and comparing slide positions measures the fast
integrator's error alone (with no controller to hide it).

Far slower than real time (docs/benchmarks.md): for tests and the benchmark, not for control.
"""

from __future__ import annotations

import numpy as np
from piezoworm_ros.core.model import plant as _plant
from piezoworm_ros.core.model.params import AmplifierParameters, PlantParameters
from piezoworm_ros.core.model.plant import contact_mode_matrices, PiezowormPlant
from scipy.integrate import solve_ivp


class ReferencePlant:
    """
    The plant of :class:`PiezowormPlant`, integrated by ``solve_ivp``.

    Parameters
    ----------
    plant, amplifier : PlantParameters, AmplifierParameters
        Model parameters.
    sample_time : float
        Sample period of the held control signals (s).
    rtol : float
        Relative tolerance of the integration.

    """

    def __init__(self, plant: PlantParameters, amplifier: AmplifierParameters,
                 sample_time: float, rtol: float = 1e-10) -> None:
        self.fast = PiezowormPlant(plant, amplifier, sample_time)
        self.sample_time = sample_time
        self.rtol = rtol
        self.modes = {}
        for nu in (_plant.SLIP, _plant.STUCK):
            for nc in (_plant.SLIP, _plant.STUCK):
                self.modes[_plant.mode_index(nu, nc)] = contact_mode_matrices(plant, nu, nc)
        self.atol = np.array([1e-16, 1e-12, 1e-16, 1e-12, 1e-16, 1e-12])

    def load_state(self, other: PiezowormPlant) -> None:
        """
        Start from the state and contact mode of a fast plant.

        Parameters
        ----------
        other : PiezowormPlant
            The plant to copy (not modified).

        """
        self.fast.state[:] = other.state
        self.fast.contact[:] = other.contact

    @property
    def state(self) -> np.ndarray:
        """Plant state vector (same layout as :class:`PiezowormPlant`)."""
        return self.fast.state

    def _pieces(self, extender_signal: float, clamp_signal: float):
        """Exact amplifier pieces of one sample: (t_a, t_b, ve_a, ve_rate, vc_a, vc_rate)."""
        s = self.fast.scalars
        h = self.sample_time
        gain, vmax = s[_plant.P_AMP_GAIN], s[_plant.P_MAX_OUT]
        ve0, vc0 = self.state[_plant.V_EXT_OUT], self.state[_plant.V_C_OUT]
        ve_target = min(max(extender_signal * gain, 0.0), vmax)
        vc_target = min(max(clamp_signal * gain, 0.0), vmax)
        ve_rate, ve_time = _plant._slew(ve0, ve_target, s[_plant.P_EXT_SLEW])
        vc_rate, vc_time = _plant._slew(vc0, vc_target, s[_plant.P_CLAMP_SLEW])
        points = {h}
        for t in (ve_time, vc_time):
            if 0.0 < t < h:
                points.add(t)
        if vc_rate != 0.0:
            for threshold in (s[_plant.P_NU_THRESHOLD], s[_plant.P_NC_THRESHOLD]):
                tc = (threshold - vc0) / vc_rate
                if 0.0 < tc < min(vc_time, h):
                    points.add(tc)
        bounds = sorted(points)
        pieces = []
        t_a = 0.0
        for t_b in bounds:
            t_mid = 0.5 * (t_a + t_b)
            pieces.append((t_a, t_b,
                           ve0 + ve_rate * min(t_a, ve_time), ve_rate if t_mid < ve_time else 0.0,
                           vc0 + vc_rate * min(t_a, vc_time), vc_rate if t_mid < vc_time else 0.0))
            t_a = t_b
        final = (ve_target if ve_time <= h else ve0 + ve_rate * h,
                 vc_target if vc_time <= h else vc0 + vc_rate * h)
        return pieces, final

    def step(self, extender_signal: float, clamp_signal: float, load: float = 0.0) -> None:
        """
        Advance one sample with the signals held, like :meth:`PiezowormPlant.step`.

        Parameters
        ----------
        extender_signal, clamp_signal : float
            Amplifier inputs for the sample (signal volts).
        load : float
            External force on the slide (N).

        """
        s = self.fast.scalars
        contact = self.fast.contact
        pieces, final = self._pieces(extender_signal, clamp_signal)
        for t_a, t_b, ve_a, ve_r, vc_a, vc_r in pieces:
            cap_nu, cap_nc = _plant._capacity(s, vc_a)
            _plant._resolve(self.state, contact, s, self.fast.fq, self.fast.fu, ve_a,
                            cap_nu, cap_nc, load)
            self._integrate(t_b - t_a, ve_a, ve_r, vc_a, vc_r, load)
        self.state[_plant.V_EXT_OUT], self.state[_plant.V_C_OUT] = final

    def _integrate(self, duration: float, ve_a: float, ve_r: float, vc_a: float,
                   vc_r: float, load: float) -> None:
        s = self.fast.scalars
        contact = self.fast.contact
        t = 0.0
        stalls = 0
        while duration - t > 1e-15:
            m = int(contact[0] + 2 * contact[1])
            A, B, Fq, Fu = self.modes[m]
            sig_nu, sig_nc = float(contact[2]), float(contact[3])

            def caps(time):
                return _plant._capacity(s, vc_a + vc_r * time)

            def inputs(time):
                cn, cc = caps(time)
                return np.array([ve_a + ve_r * time, sig_nu * cn, sig_nc * cc, load])

            def rhs(time, q):
                return A @ q + B @ inputs(time)

            events = []
            for i in range(2):
                if contact[i] == _plant.STUCK:
                    for sign in (1.0, -1.0):
                        def ev(time, q, i=i, sign=sign):
                            f = Fq[i] @ q + Fu[i] @ inputs(time)
                            return caps(time)[i] + 2.0 * s[_plant.P_FORCE_TOL] - sign * f
                        ev.terminal, ev.direction = True, -1
                        events.append(ev)
                else:
                    vel = _plant.V_NU if i == 0 else _plant.V_NC
                    sigma = sig_nu if i == 0 else sig_nc

                    def ev(time, q, i=i, vel=vel, sigma=sigma):
                        if caps(time)[i] <= 0.0:
                            return 1.0
                        return sigma * (q[vel] - q[_plant.V_S])
                    ev.terminal, ev.direction = True, -1
                    events.append(ev)
            sol = solve_ivp(rhs, (t, duration), self.state[:6].copy(), method='Radau',
                            jac=A, rtol=self.rtol, atol=self.atol, events=events)
            self.state[:6] = sol.y[:, -1]
            t_new = float(sol.t[-1])
            if sol.status == 1:
                before = contact.copy()
                cn, cc = caps(t_new)
                _plant._resolve(self.state, contact, s, self.fast.fq, self.fast.fu,
                                ve_a + ve_r * t_new, cn, cc, load)
                if np.array_equal(before, contact):
                    # an event the mode logic does not act on: nudge past it
                    stalls += 1
                    if stalls > 3:
                        fired = [i for i, te in enumerate(sol.t_events) if len(te)]
                        raise RuntimeError(
                            f'reference integration stalled at an event: events {fired}, '
                            f'contact {contact}, t {t_new}, values '
                            f'{[ev(t_new, self.state[:6]) for ev in events]}')
                    t_new = min(duration, t_new + 1e-12)
                else:
                    stalls = 0
            t = t_new


def replay(plant: PlantParameters, amplifier: AmplifierParameters, sample_time: float,
           initial: PiezowormPlant, extender_signal: np.ndarray, clamp_signal: np.ndarray,
           load: float = 0.0, rtol: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """
    Replay held control signals open loop through the fast and the reference plant.

    Parameters
    ----------
    plant, amplifier, sample_time
        The model.
    initial : PiezowormPlant
        State to start both integrators from (not modified).
    extender_signal, clamp_signal : ndarray
        Signals (V) of each sample, e.g. recorded from a closed-loop run.
    load : float
        External force on the slide (N).
    rtol : float
        Relative tolerance of the reference integration.

    Returns
    -------
    fast, reference : ndarray
        Slide position (m) at the start of every sample and after the last one.

    """
    fast = PiezowormPlant(plant, amplifier, sample_time)
    fast.state[:] = initial.state
    fast.contact[:] = initial.contact
    ref = ReferencePlant(plant, amplifier, sample_time, rtol=rtol)
    ref.load_state(initial)
    n = len(extender_signal)
    out_fast = np.empty(n + 1)
    out_ref = np.empty(n + 1)
    out_fast[0] = out_ref[0] = initial.state[_plant.X_S]
    for k in range(n):
        fast.step(extender_signal[k], clamp_signal[k], load)
        ref.step(extender_signal[k], clamp_signal[k], load)
        out_fast[k + 1] = fast.state[_plant.X_S]
        out_ref[k + 1] = ref.state[_plant.X_S]
    return out_fast, out_ref
