"""
Parameters of one piezoworm axis: plant, amplifiers, encoder, controller, sampling.

Every number of the model is a field of a frozen dataclass, with its
:class:`~piezoworm_ros.core.parameters.ParamSpec` (unit, one-line description, range) in
the field's metadata: :meth:`AxisParameters.specs`, from which the nodes declare and
document them. Defaults are Table I of the paper as read in PAPER_NOTES.md,
in SI units. Each class validates itself on construction and raises
:class:`~piezoworm_ros.core.errors.ParameterError` naming the offending field.

A whole axis is described by :class:`AxisParameters`; :meth:`AxisParameters.to_flat`
and :meth:`AxisParameters.from_flat` map it to and from dotted names such as
``plant.slide_mass``, which is how the nodes expose them as ROS parameters.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import math
from typing import Any, Mapping

from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.parameters import ParamSpec, value_range


def _param(default: Any, unit: str, description: str, *, low: float | None = None,
           high: float | None = None) -> Any:
    """Declare a dataclass field with its spec (:meth:`AxisParameters.specs` names it)."""
    spec = ParamSpec('', default, description, value_range(low, high), unit)
    return field(default=default, metadata={'spec': spec})


def _require(name: str, ok: bool, message: str) -> None:
    if not ok:
        raise ParameterError(f'{name}: {message}')


def _require_integer(name: str, value: Any) -> None:
    _require(name, not isinstance(value, bool) and float(value) == int(value),
             f'must be a whole number, got {value!r}')


def _check_finite_fields(obj: Any, prefix: str) -> None:
    """Refuse non-finite numbers and values outside the documented range of each field."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = prefix + f.name
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        _require(name, math.isfinite(value), f'must be finite, got {value!r}')
        spec = f.metadata.get('spec')
        low, high = (spec.low, spec.high) if spec is not None else (None, None)
        if low is not None:
            _require(name, value >= low, f'must be >= {low:g}, got {value!r}')
        if high is not None:
            _require(name, value <= high, f'must be <= {high:g}, got {value!r}')


_POSITIVE = 1e-300


@dataclass(frozen=True)
class PlantParameters:
    """Lumped model of one actuator and its slide (eqs. 1-7, Table I), SI units."""

    nu_clamp_mass: float = _param(0.045, 'kg', 'mass of the normally-unclamped clamp',
                                  low=_POSITIVE)
    nc_clamp_mass: float = _param(0.045, 'kg', 'mass of the normally-clamped clamp',
                                  low=_POSITIVE)
    nu_flexure_stiffness: float = _param(37e6, 'N/m', 'return flexure stiffness, NU clamp',
                                         low=_POSITIVE)
    nc_flexure_stiffness: float = _param(37e6, 'N/m', 'return flexure stiffness, NC clamp',
                                         low=_POSITIVE)
    nu_flexure_damping: float = _param(258.0, 'N s/m', 'return flexure damping, NU clamp',
                                       low=0.0)
    nc_flexure_damping: float = _param(258.0, 'N s/m', 'return flexure damping, NC clamp',
                                       low=0.0)
    nu_friction_slope: float = _param(0.0533, 'N/V',
                                      'NU clamp friction capacity per volt above its threshold',
                                      low=_POSITIVE)
    nc_friction_slope: float = _param(-0.0533, 'N/V',
                                      'NC clamp friction capacity slope (negative: it grips '
                                      'below its threshold)', high=-_POSITIVE)
    nu_threshold_voltage: float = _param(20.0, 'V', 'clamp voltage at which the NU clamp '
                                         'starts to grip (gap threshold)', low=0.0)
    nc_threshold_voltage: float = _param(180.0, 'V', 'clamp voltage at which the NC clamp '
                                         'lets go (gap threshold)', low=0.0)
    slide_mass: float = _param(0.685, 'kg', 'slide plus payload (plus any carried axis)',
                               low=_POSITIVE)
    extender_stiffness: float = _param(38e6, 'N/m', 'extender piezostack stiffness k_p',
                                       low=_POSITIVE)
    extender_free_stroke: float = _param(19.5e-6, 'm', 'extender free expansion at max_voltage',
                                         low=_POSITIVE)
    max_voltage: float = _param(200.0, 'V', 'piezo voltage of the full free stroke',
                                low=_POSITIVE)
    stick_velocity: float = _param(1e-6, 'm/s', 'relative clamp-slide speed below which a '
                                   'clamp that reaches zero slip is taken as stuck (v_0)',
                                   low=_POSITIVE)

    def __post_init__(self) -> None:
        _check_finite_fields(self, 'plant.')
        _require('plant.nc_threshold_voltage',
                 self.nu_threshold_voltage < self.nc_threshold_voltage,
                 f'must be above plant.nu_threshold_voltage ({self.nu_threshold_voltage:g} V) so '
                 f'that both clamps grip during a switch, got {self.nc_threshold_voltage:g} V')
        _require('plant.nc_threshold_voltage', self.nc_threshold_voltage <= self.max_voltage,
                 f'must not exceed plant.max_voltage ({self.max_voltage:g} V), '
                 f'got {self.nc_threshold_voltage:g} V')

    @property
    def extender_force_per_volt(self) -> float:
        """Blocked force of the extender per piezo volt, k_p L_max / V_max (N/V)."""
        return self.extender_stiffness * self.extender_free_stroke / self.max_voltage

    def nu_capacity(self, clamp_voltage: float) -> float:
        """
        Friction capacity of the NU clamp at a clamp voltage, eq. (7a).

        Parameters
        ----------
        clamp_voltage : float
            Common clamp voltage (V).

        Returns
        -------
        float
            The capacity (N), 0 below the threshold.

        """
        return max(0.0, self.nu_friction_slope * (clamp_voltage - self.nu_threshold_voltage))

    def nc_capacity(self, clamp_voltage: float) -> float:
        """
        Friction capacity of the NC clamp at a clamp voltage, eq. (7b).

        Parameters
        ----------
        clamp_voltage : float
            Common clamp voltage (V).

        Returns
        -------
        float
            The capacity (N), 0 above the threshold.

        """
        return max(0.0, self.nc_friction_slope * (clamp_voltage - self.nc_threshold_voltage))


@dataclass(frozen=True)
class AmplifierParameters:
    """The two piezo amplifiers of an axis (gain 20, 0-200 V, current-limited slew)."""

    gain: float = _param(20.0, 'V/V', 'amplifier gain from control signal to piezo volts',
                         low=_POSITIVE)
    max_output_voltage: float = _param(200.0, 'V', 'amplifier output saturation',
                                       low=_POSITIVE)
    # 1 A peak into the ~2 uF clamp stack: slew = I / C = pi * 800 Hz * 200 Vpp.
    clamp_slew_rate: float = _param(math.pi * 800.0 * 200.0, 'V/s',
                                    'clamp amplifier slew limit (1 A, 800 Hz full swing: '
                                    'about 0.4 ms for 0-200 V)', low=_POSITIVE)
    extender_slew_rate: float = _param(math.pi * 800.0 * 200.0, 'V/s',
                                       'extender amplifier slew limit', low=_POSITIVE)

    def __post_init__(self) -> None:
        _check_finite_fields(self, 'amplifier.')

    @property
    def clamp_switch_time(self) -> float:
        """Time of a full 0 to max_output_voltage clamp swing (s)."""
        return self.max_output_voltage / self.clamp_slew_rate


@dataclass(frozen=True)
class EncoderParameters:
    """The slide's linear encoder: quantisation and measurement noise."""

    resolution: float = _param(10e-9, 'm', 'encoder resolution (quantisation step)',
                               low=_POSITIVE)
    # 0.5 nm: small enough that the +-1 count limit cycle of the quantised loop dominates
    # the error, as in the paper (nm-regime RMS and the 1 um step's +-10 nm steady state);
    # the high-gain regulator turns larger white noise into real slide motion. The paper's
    # +-20 nm floor is vibration and air (DisturbanceParameters). Figures: docs/benchmarks.md.
    noise_std: float = _param(0.5e-9, 'm', 'standard deviation of white position noise '
                              'before quantisation', low=0.0)

    def __post_init__(self) -> None:
        _check_finite_fields(self, 'encoder.')


@dataclass(frozen=True)
class RegulatorParameters:
    """
    Regulatory controller, eq. (10): K (1 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2).

    The error enters in metres and the extender signal leaves in signal volts, so the gain
    is in V/m (3.132 V/um in the paper). The NC regulator is the negative of this one.
    """

    gain: float = _param(3.132e6, 'V/m', 'regulator gain K (eq. 10), NU clamp engaged')
    numerator_1: float = _param(-1.5192, '1', 'regulator numerator coefficient of z^-1')
    numerator_2: float = _param(0.5772, '1', 'regulator numerator coefficient of z^-2')
    denominator_1: float = _param(-0.8357, '1', 'regulator denominator coefficient of z^-1')
    denominator_2: float = _param(-0.1643, '1', 'regulator denominator coefficient of z^-2')

    feedforward_gain: float = _param(0.0, 'V/m', 'extender signal per metre of reference '
                                     'change, added to the regulator output (0: the paper; '
                                     'the inverse plant DC gain, 1/0.656 V/um, cancels the '
                                     'tracking lag)', low=0.0)
    feedforward_max_speed: float = _param(5e-3, 'm/s', 'a reference that changes faster than '
                                          'this within one sample is a step: it gets no '
                                          'feedforward and is left to the regulator',
                                          low=_POSITIVE)
    inverse_hysteresis_width: float = _param(0.0, '1', 'loop width (fraction of the stroke) '
                                             'of the extender hysteresis the controller '
                                             'inverts as feedforward (0: none, the paper)',
                                             low=0.0, high=0.3)
    inverse_hysteresis_operators: int = _param(8, '1', 'play operators of the inverted '
                                               'hysteresis model', low=1, high=32)

    def __post_init__(self) -> None:
        _check_finite_fields(self, 'regulator.')
        _require_integer('regulator.inverse_hysteresis_operators',
                         self.inverse_hysteresis_operators)
        _require('regulator.gain', self.gain != 0.0, 'must not be zero')


@dataclass(frozen=True)
class SupervisorParameters:
    """
    Supervisory controller, eq. (8), with hysteretic extender limits (signal volts).

    A switch at the upper limit widens the upper limit to ``widened_upper`` until the
    extender signal falls below ``upper_limit - restore_margin``; likewise at the lower
    limit. ``signal_min <= widened_lower <= lower_limit < upper_limit <= widened_upper
    <= signal_max`` must hold.
    """

    signal_min: float = _param(0.0, 'V', 'lowest extender signal')
    signal_max: float = _param(10.0, 'V', 'highest extender signal')
    lower_limit: float = _param(2.0, 'V', 'initial lower switching limit u_LL')
    upper_limit: float = _param(8.0, 'V', 'initial upper switching limit u_UL')
    widened_lower: float = _param(0.0, 'V', 'lower limit after a switch at the lower limit')
    widened_upper: float = _param(10.0, 'V', 'upper limit after a switch at the upper limit')
    restore_margin: float = _param(1.0, 'V', 'how far the extender signal must come back '
                                   'inside a widened limit before it is restored', low=_POSITIVE)
    initial_extender_signal: float = _param(5.0, 'V', 'extender signal at start-up')
    start_on_nu: bool = _param(True, '', 'start with the NU clamp engaged (clamp signal 10 V); '
                               'false starts on the NC clamp (0 V)')
    switch_hold_time: float = _param(0.0, 's', 'after a switch, hold the extender signal and '
                                     'allow no further switch for this long, while both '
                                     'clamps grip (0: the paper)', low=0.0, high=1.0)
    glitch_learning_gain: float = _param(0.0, 'V/m', 'extender signal learnt per metre of '
                                         'error after a clamp switch, per switch, into the '
                                         'change-over feedforward of that kind of switch '
                                         '(0: none, the paper)', low=0.0, high=1e8)
    glitch_window: float = _param(10e-3, 's', 'how long after a switch the learnt '
                                  'change-over feedforward acts', low=_POSITIVE, high=0.05)

    def __post_init__(self) -> None:
        _check_finite_fields(self, 'supervisor.')
        order = [('signal_min', self.signal_min), ('widened_lower', self.widened_lower),
                 ('lower_limit', self.lower_limit), ('upper_limit', self.upper_limit),
                 ('widened_upper', self.widened_upper), ('signal_max', self.signal_max)]
        for (name_a, a), (name_b, b) in zip(order, order[1:]):
            strict = name_a == 'lower_limit'
            ok = a < b if strict else a <= b
            _require(f'supervisor.{name_b}', ok,
                     f'must be {">" if strict else ">="} supervisor.{name_a} ({a:g} V), '
                     f'got {b:g} V')
        _require('supervisor.restore_margin',
                 self.lower_limit + self.restore_margin <= self.upper_limit - self.restore_margin,
                 f'{self.restore_margin:g} V is too wide for limits {self.lower_limit:g} V and '
                 f'{self.upper_limit:g} V')
        _require('supervisor.initial_extender_signal',
                 self.lower_limit <= self.initial_extender_signal <= self.upper_limit,
                 f'must lie within the switching limits [{self.lower_limit:g}, '
                 f'{self.upper_limit:g}] V, got {self.initial_extender_signal:g} V')


@dataclass(frozen=True)
class DisturbanceParameters:
    """
    Floor vibration and air: band-limited random force on the slide and encoder motion.

    White noise through a second-order band-pass filter (centre ``center_frequency``, -3 dB
    width ``bandwidth``), scaled to ``force_rms`` (a force on the slide) and, from a second
    stream, to ``displacement_rms`` (the encoder's read head moving against its scale,
    added to the reading); seeded from the axis' noise seed on streams of their own. Both
    0 is off (the ideal model).
    """

    force_rms: float = _param(0.0, 'N', 'RMS of the disturbance force on the slide (0: off)',
                              low=0.0, high=100.0)
    displacement_rms: float = _param(0.0, 'm', 'RMS of the disturbance displacement of the '
                                     'encoder reading (0: off)', low=0.0, high=1e-6)
    center_frequency: float = _param(60.0, 'Hz', 'centre of the disturbance band',
                                     low=0.1, high=2000.0)
    bandwidth: float = _param(80.0, 'Hz', '-3 dB width of the disturbance band',
                              low=0.1, high=2000.0)

    def __post_init__(self) -> None:
        _check_finite_fields(self, 'disturbance.')
        _require('disturbance.bandwidth', self.bandwidth < 2.0 * self.center_frequency,
                 f'must be below twice disturbance.center_frequency '
                 f'({2.0 * self.center_frequency:g} Hz), got {self.bandwidth:g} Hz')


@dataclass(frozen=True)
class HysteresisParameters:
    """
    Rate-independent hysteresis of the extender stack (lab model).

    A Prandtl-Ishlinskii operator on the extender signal
    (:mod:`~piezoworm_ros.core.model.hysteresis`); ``width`` is the major loop's width at
    mid-stroke as a fraction of the stroke. ``width = 0`` is off (the ideal model).
    """

    width: float = _param(0.0, '1', 'major-loop width of the extender hysteresis, fraction '
                          'of the stroke (0: off)', low=0.0, high=0.3)
    operators: int = _param(8, '1', 'play operators of the hysteresis model', low=1, high=32)

    def __post_init__(self) -> None:
        _check_finite_fields(self, 'hysteresis.')
        _require_integer('hysteresis.operators', self.operators)


@dataclass(frozen=True)
class GlitchParameters:
    """
    The clamps' change-over glitch: each pad's preload pushes the slide as it grips.

    While a clamp's grip builds up or falls away (its friction capacity between zero and
    full), the tangential part of its preload pushes the slide with ``F b(g)``, ``g`` the
    grip fraction (capacity over full capacity) and ``b(g) = 4 g (1 - g)``: zero open and
    fully gripped, ``F`` at half grip. The two clamps differ (asymmetry); the sign is the
    direction of the push. Both 0 is off (the ideal model).
    """

    nu_preload_force: float = _param(0.0, 'N', 'peak push of the NU clamp on the slide '
                                     'while it grips or lets go (0: off)',
                                     low=-50.0, high=50.0)
    nc_preload_force: float = _param(0.0, 'N', 'peak push of the NC clamp on the slide '
                                     'while it grips or lets go (0: off)',
                                     low=-50.0, high=50.0)

    def __post_init__(self) -> None:
        _check_finite_fields(self, 'glitch.')


@dataclass(frozen=True)
class CouplingParameters:
    """
    Cross-coupling of the stacked axes (two-axis stage only; lab model).

    The upper axis (y) is mounted ``non_orthogonality`` off square on the lower slide (x),
    so each axis' slide acceleration pushes the other: ``F_x = -c a_y`` and ``F_y = -c a_x``
    with ``c = m_y sin(angle)`` (the symmetric off-diagonal term of the stage's mass
    matrix). The upper axis' value is used; 0 is off (the ideal model).
    """

    non_orthogonality: float = _param(0.0, 'rad', 'angle by which the upper axis is off '
                                      'square to the lower one (0: off)',
                                      low=-0.1, high=0.1)

    def __post_init__(self) -> None:
        _check_finite_fields(self, 'coupling.')


@dataclass(frozen=True)
class AxisParameters:
    """Everything one simulated axis needs: sampling, plant, amplifiers, encoder, controller."""

    sample_rate: float = _param(10_000.0, 'Hz', 'controller sample rate (zero-order hold)',
                                low=_POSITIVE)
    plant: PlantParameters = field(default_factory=PlantParameters)
    amplifier: AmplifierParameters = field(default_factory=AmplifierParameters)
    encoder: EncoderParameters = field(default_factory=EncoderParameters)
    regulator: RegulatorParameters = field(default_factory=RegulatorParameters)
    supervisor: SupervisorParameters = field(default_factory=SupervisorParameters)
    disturbance: DisturbanceParameters = field(default_factory=DisturbanceParameters)
    hysteresis: HysteresisParameters = field(default_factory=HysteresisParameters)
    glitch: GlitchParameters = field(default_factory=GlitchParameters)
    coupling: CouplingParameters = field(default_factory=CouplingParameters)

    def __post_init__(self) -> None:
        _check_finite_fields(self, '')
        signal_to_volts = self.amplifier.gain * self.supervisor.signal_max
        _require('amplifier.gain',
                 signal_to_volts <= self.amplifier.max_output_voltage * (1 + 1e-12),
                 f'{self.amplifier.gain:g} V/V times supervisor.signal_max '
                 f'({self.supervisor.signal_max:g} V) exceeds amplifier.max_output_voltage '
                 f'({self.amplifier.max_output_voltage:g} V)')

    @property
    def sample_time(self) -> float:
        """Sample period (s)."""
        return 1.0 / self.sample_rate

    _GROUPS = ('plant', 'amplifier', 'encoder', 'regulator', 'supervisor', 'disturbance',
               'hysteresis', 'glitch', 'coupling')
    #: The groups of the lab model's effects (all off by default: the ideal model).
    LAB_GROUPS = ('disturbance', 'hysteresis', 'glitch', 'coupling')

    def to_flat(self) -> dict[str, float | bool]:
        """Return every number as ``{'group.field': value}`` (plus ``sample_rate``)."""
        flat: dict[str, float | bool] = {'sample_rate': self.sample_rate}
        for group in self._GROUPS:
            for f in dataclasses.fields(getattr(self, group)):
                flat[f'{group}.{f.name}'] = getattr(getattr(self, group), f.name)
        return flat

    @classmethod
    def from_flat(cls, values: Mapping[str, float | bool],
                  base: 'AxisParameters | None' = None) -> 'AxisParameters':
        """
        Build parameters from dotted names, starting from ``base`` (defaults if None).

        Parameters
        ----------
        values : mapping
            ``{'group.field': value}`` (and ``sample_rate``) to change.
        base : AxisParameters, optional
            The parameters the changes apply to.

        Returns
        -------
        AxisParameters
            ``base`` with the changes, validated.

        Raises
        ------
        ParameterError
            For an unknown name or any value the groups refuse.

        """
        base = base if base is not None else cls()
        changes: dict[str, dict[str, Any]] = {group: {} for group in cls._GROUPS}
        top: dict[str, Any] = {}
        for name, value in values.items():
            group, _, key = name.partition('.')
            if not key and group == 'sample_rate':
                top['sample_rate'] = float(value)
                continue
            if group not in changes or key not in {f.name for f in
                                                   dataclasses.fields(getattr(base, group))}:
                raise ParameterError(f'{name}: unknown axis parameter')
            changes[group][key] = value
        groups = {group: dataclasses.replace(getattr(base, group), **kv)
                  for group, kv in changes.items() if kv}
        return dataclasses.replace(base, **top, **groups)

    @classmethod
    def specs(cls) -> list[ParamSpec]:
        """Return the spec of every flat name, in the order of :meth:`to_flat`."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        out = [fields['sample_rate'].metadata['spec'].replace(name='sample_rate')]
        for group in cls._GROUPS:
            for f in dataclasses.fields(fields[group].default_factory):
                out.append(f.metadata['spec'].replace(name=f'{group}.{f.name}'))
        return out
