r"""
Rate-independent piezo hysteresis: a Prandtl-Ishlinskii operator and its exact inverse.

The extender's expansion lags its voltage along a hysteresis loop (PZT stacks: 10-15 % of
the stroke; Devasia, Eleftheriou and Moheimani, "A survey of control issues in
nanopositioning", IEEE Trans. Control Syst. Technol. 15(5), 2007, pp. 802-823). It is
modelled by the classical Prandtl-Ishlinskii (PI) operator (Kuhnen, "Modeling,
identification and compensation of complex hysteretic nonlinearities: a modified
Prandtl-Ishlinskii approach", European Journal of Control 9(4), 2003, pp. 407-418): a
linear part plus ``n`` equal-weight play (backlash) operators,

.. math::

    p_i[k] = \min(\max(p_i[k-1], u[k] - r_i), u[k] + r_i), \qquad
    y[k] = w_0 u[k] + w \sum_i p_i[k] + c

acting on the extender signal ``u`` (signal volts, span ``U = signal_max``) and giving the
*effective* signal ``y`` that the linear plant model turns into force. The thresholds are
``r_i = (i / n) U / 4`` (``i = 1..n``), so every play is saturated at mid-stroke of a full
``0 .. U`` cycle, and the weights are fixed by two conditions that make ``width`` the only
shape parameter:

- the major loop (``u`` cycling over ``0 .. U``) spans the full output ``0 .. U`` (the
  stroke is kept): ``w_0 = 1 - w (3 n - 1) / 4``;
- its width at mid-input is ``width * U``: ``w = 4 width / (n + 1)``.

The offset ``c`` makes ``y = u`` at the initial signal with every play at rest there, so
the plant starts in the equilibrium of the ideal model. The small-signal gain (no play
moving) is ``w_0``, below the large-signal gain 1, as measured on PZT stacks.

The inverse (used by the switching-aware controller as feedforward) is exact: ``y(u)``
from a given play state is continuous, piecewise linear and strictly increasing in ``u``
(slope at least ``w_0``), so bisection on a bracket of width ``|y* - y(u_prev)| / w_0``
finds the ``u`` giving ``y*`` to 1e-12 V.

Parameter vector (float64[5 + n]): ``[n, w0, w, c, U, r_1 .. r_n]``; state: the play
outputs ``p_1 .. p_n``. ``n = 0`` is the identity (hysteresis off).
"""

from __future__ import annotations

from numba import njit
import numpy as np
from piezoworm_ros.core.errors import ParameterError

__all__ = ['pi_vectors', 'pi_apply', 'pi_inverse', 'pi_weights', 'major_loop_width']

H_COUNT, H_W0, H_W, H_OFFSET, H_SPAN = range(5)
H_HEADER = 5


def pi_weights(width: float, operators: int) -> tuple[float, float]:
    """
    Linear weight ``w0`` and play weight ``w`` for a loop ``width`` (fraction of stroke).

    Parameters
    ----------
    width : float
        Major-loop width at mid-input, fraction of the stroke.
    operators : int
        Number of play operators ``n`` (>= 1).

    Returns
    -------
    w0, w : float
        The weights of the module docstring.

    Raises
    ------
    ParameterError
        For fewer than one operator, or a width that leaves ``w0 <= 0``.

    """
    if operators < 1:
        raise ParameterError(f'hysteresis operators: must be >= 1, got {operators!r}')
    w = 4.0 * width / (operators + 1)
    w0 = 1.0 - w * (3 * operators - 1) / 4.0
    if not w0 > 0.0:
        raise ParameterError(f'hysteresis width {width:g} is too wide for {operators} '
                             'operators (the small-signal gain would not be positive)')
    return w0, w


def pi_vectors(width: float, operators: int, span: float,
               initial_signal: float) -> tuple[np.ndarray, np.ndarray]:
    """
    Parameter vector and initial play state of a PI operator (see the module docstring).

    Parameters
    ----------
    width : float
        Major-loop width, fraction of the stroke; 0 gives the identity (``n = 0``).
    operators : int
        Number of play operators.
    span : float
        Input span ``U`` (signal volts).
    initial_signal : float
        Input at start (V); the output equals it there.

    Returns
    -------
    k : ndarray
        Parameter vector ``[n, w0, w, c, U, r_1 .. r_n]``.
    plays : ndarray
        Initial play state (one element for the identity).

    """
    if width == 0.0:
        return np.zeros(H_HEADER), np.zeros(1)
    n = int(operators)
    w0, w = pi_weights(width, n)
    k = np.zeros(H_HEADER + n)
    k[H_COUNT], k[H_W0], k[H_W], k[H_SPAN] = n, w0, w, span
    k[H_OFFSET] = initial_signal * (1.0 - w0 - w * n)
    k[H_HEADER:] = (np.arange(1, n + 1) / n) * span / 4.0
    return k, np.full(n, float(initial_signal))


def major_loop_width(width: float, span: float) -> float:
    """
    Width of the major loop at mid-input (signal volts).

    Parameters
    ----------
    width : float
        Loop width, fraction of the stroke.
    span : float
        Input span (V).

    Returns
    -------
    float
        ``width * span`` (V).

    """
    return width * span


# Without reference counting, as the plant's advance_sample (they allocate nothing).
@njit(cache=True, _nrt=False)
def _output(k, plays, u, update):
    """Output for input ``u`` from play state ``plays``; moves the plays when ``update``."""
    n = int(k[H_COUNT])
    total = 0.0
    for i in range(n):
        r = k[H_HEADER + i]
        p = min(max(plays[i], u - r), u + r)
        if update:
            plays[i] = p
        total += p
    return k[H_W0] * u + k[H_W] * total + k[H_OFFSET]


@njit(cache=True, inline='always')
def pi_apply(k, plays, u):
    """Advance the operator by one input sample ``u``; returns the output (identity if off)."""
    if k[H_COUNT] == 0.0:
        return u
    return _output(k, plays, u, True)


@njit(cache=True, _nrt=False)
def pi_inverse(k, plays, u_prev, target):
    """
    Input that makes the operator put out ``target`` from its state; moves the plays.

    ``u_prev`` is the last input (the plays' state came from it); it starts the bracket.
    """
    if k[H_COUNT] == 0.0:
        return target
    y_prev = _output(k, plays, u_prev, False)
    reach = abs(target - y_prev) / k[H_W0] + 1e-12
    lo, hi = u_prev - reach, u_prev + reach
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _output(k, plays, mid, False) < target:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-13:
            break
    u = 0.5 * (lo + hi)
    _output(k, plays, u, True)
    return u
