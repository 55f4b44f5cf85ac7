"""
The parameters of both nodes, declared once: what they declare, check and document.

- axis node (:func:`axis_schema`): its own (:data:`AXIS_SPECS`, ``backend`` first, since
  the backend brings its own settings), ``require_homing`` (its default is the backend's),
  the backend's settings as ``<backend>.<key>`` and every
  :class:`~piezoworm_ros.core.model.params.AxisParameters` flat name but ``sample_rate``
  (that is ``sample_rate_hz``); the rules are :func:`axis_config`'s refusals;
- stage node (:func:`stage_schema`): ``axes`` (:data:`AXES_SPEC`, declared first: it names
  the per-axis ones), :data:`STAGE_SPECS`, and :data:`STAGE_AXIS_SPECS` per axis as
  ``<axis>.<name>``.

A name the two nodes share means the same on both. The motion limits take their meaning
from :data:`LIMIT_MEANINGS` (``max_jerk`` 0 is no jerk limit on both; :func:`jerk_limit`
makes it the planner's ``math.inf``); where the defaults differ, the description says why.
``make docs`` writes docs/parameters.md from these tables.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Mapping

from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.backends.base import AxisBackend
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.parameters import jerk_limit, ParameterSchema, ParamSpec

#: What each motion limit is on both nodes: (what, unit, what 0 means or '').
LIMIT_MEANINGS = {
    'travel_min': ('soft travel limit, low end', 'm', ''),
    'travel_max': ('soft travel limit, high end', 'm', ''),
    'max_velocity': ('velocity limit', 'm/s', ''),
    'max_acceleration': ('acceleration limit', 'm/s^2', ''),
    'max_jerk': ('jerk limit', 'm/s^3', '0 = no jerk limit (acceleration-limited moves)'),
}


def _limit(name: str, default: float, range_: tuple, use: str) -> ParamSpec:
    """Declare the motion limit ``name`` with its shared meaning and this node's ``use``."""
    what, unit, zero = LIMIT_MEANINGS[name]
    return ParamSpec(name, default, f'{what} {use}' + (f'; {zero}' if zero else ''), range_,
                     unit)


# ---------------------------------------------------------------------------- the axis node

#: Which backend drives the axis; declared first, since the backend brings its own settings.
BACKEND_SPEC = ParamSpec(
    'backend', 'sim', 'axis backend, a name registered in the piezoworm_ros.backends entry '
    'points (sim: the simulated plant; device: the I/O device); its settings are the '
    'parameters <backend>.<name>', startup_only=True)
#: The axis node's own parameters (:func:`axis_schema` adds the rest).
AXIS_SPECS = [
    BACKEND_SPEC,
    ParamSpec('sample_rate_hz', 10_000.0, 'control sample rate (AxisParameters.sample_rate)',
              (100.0, 100_000.0), 'Hz', startup_only=True),
    ParamSpec('batch_period', 0.01, 'wall-clock period of the loop batches (each one '
              'publishes ~/state as it ends)', (1e-4, 0.01), 's', startup_only=True),
    ParamSpec('idle_batch_period', 0.05, 'wall-clock period of the loop batches while the '
              'axis rests (holding, disabled or in fault for 0.5 s, no command): every sample '
              'still runs, in fewer wake-ups, and a resting state goes out as a batch ends; a '
              'command wakes the loop at once; at most batch_period is taken as batch_period; '
              'at most a period of the rate at rest is used (idle_rate_hz, or state_rate_hz '
              'with idle_rate_hz 0), as a state goes out per batch',
              (1e-4, 0.1), 's', startup_only=True),
    ParamSpec('autostart', True, 'walk the managed node to active at start (configure, '
              'activate); false: unconfigured until asked through the lifecycle services',
              startup_only=True),
    ParamSpec('realtime_priority', 10, 'SCHED_FIFO priority of the loop thread in the loop '
              "process, or of the stream's thread when the device closes the loop (1-99), "
              '0 = normal scheduling; granted or refused is in /diagnostics',
              (0, 99), startup_only=True),
    ParamSpec('loop_cpu', -1, 'CPU the loop process is pinned to, -1 = any', (-1, 1023),
              startup_only=True),
    ParamSpec('state_rate_hz', 100.0, "rate of ~/state and /joint_states; above the stage's "
              '(50 Hz), since the stage steps its jobs on these states', (1.0, 1000.0), 'Hz'),
    ParamSpec('samples_rate_hz', 50.0, 'rate of ~/samples messages (every control sample in '
              'order: sample_rate_hz / samples_rate_hz per message; fewer, larger messages '
              'cost every reader less)', (1.0, 1000.0), 'Hz'),
    ParamSpec('idle_rate_hz', 0.0, 'rate of ~/state, /joint_states and ~/samples (every '
              'sample still, in larger messages) while the axis rests: holding, disabled or '
              'in fault with no command for 0.5 s; any command brings the full rates back at '
              'once; 0 = always the full rates', (0.0, 1000.0), 'Hz'),
    ParamSpec('feedback_rate_hz', 20.0, 'rate of move_to feedback', (10.0, 200.0), 'Hz'),
    _limit('travel_min', -25e-3, (-1.0, 1.0), '(targets, setpoints and trajectory points '
           'beyond it are refused)'),
    _limit('travel_max', 25e-3, (-1.0, 1.0), '(targets, setpoints and trajectory points '
           'beyond it are refused)'),
    _limit('max_velocity', 1e-3, (1e-9, 1.0), 'of moves, setpoints and trajectories, and the '
           'default move_to velocity'),
    _limit('max_acceleration', 0.05, (1e-6, 100.0), 'of moves and stops'),
    _limit('max_jerk', 5.0, (0.0, 1e6), 'of moves (stops are acceleration-limited)'),
    ParamSpec('tolerance', 50e-9, 'default move_to tolerance', (1e-10, 1e-3), 'm'),
    ParamSpec('settle_time', 0.05, 'default move_to settle time', (0.0, 10.0), 's'),
    ParamSpec('settle_timeout', 2.0, 'move_to aborts if not settled this long after the '
              'planned arrival', (0.01, 60.0), 's'),
    ParamSpec('following_error_limit', 20e-6, 'following error that faults the axis',
              (1e-9, 1e-2), 'm'),
    ParamSpec('stall_time', 0.1, 'window of the stall check', (1e-3, 10.0), 's'),
    ParamSpec('stall_min_error', 1e-6, 'error above which the stall check runs', (1e-9, 1e-2),
              'm'),
    ParamSpec('join_tolerance', 1e-6, 'a trajectory that follows another source (hold, move) '
              'must start within this of the reference', (1e-9, 1e-2), 'm'),
    ParamSpec('home_offset', 0.0, "the axis' zero is this far from the index mark (zero = "
              'index + home_offset)', (-1.0, 1.0), 'm'),
    ParamSpec('homing_velocity', 1e-4, '~/home search velocity (goal max_velocity 0); at '
              'most max_velocity', (1e-9, 1.0), 'm/s'),
    ParamSpec('homing_range', 0.03, 'how far ~/home searches for the index mark before it '
              'fails', (1e-6, 1.0), 'm'),
]
#: Refuse absolute motion until ~/home succeeded; its default is the backend's
#: (:attr:`AxisBackend.requires_homing`), so :func:`require_homing_spec` builds it.
_REQUIRE_HOMING_DESCRIPTION = ('refuse absolute moves, setpoints and trajectories until ~/home '
                               "succeeded; default: the backend's (true for device, false for "
                               'sim)')
#: The axis node's parameters that make its LoopLimits: its fields, same names.
LIMIT_NAMES = tuple(f.name for f in fields(LoopLimits))
LIVE_GROUPS = ('regulator.', 'supervisor.')   # AxisParameters groups that apply live
#: The lab model's plant effects (core/model/lab_model.py): the simulated backend runs the
#: ideal plant kernel, so these are refused away from their defaults (off) instead of ignored.
LAB_EFFECT_GROUPS = ('disturbance.', 'hysteresis.', 'glitch.', 'coupling.')


def require_homing_spec(backend_cls: type[AxisBackend]) -> ParamSpec:
    """Return ``require_homing`` with the default of the backend class ``backend_cls``."""
    return ParamSpec('require_homing', bool(backend_cls.requires_homing),
                     _REQUIRE_HOMING_DESCRIPTION, startup_only=True)


def backend_specs(backend_name: str, backend_cls: type[AxisBackend]) -> list[ParamSpec]:
    """Return the settings of a backend as the axis node declares them (``<backend>.<key>``)."""
    return [setting.replace(name=f'{backend_name}.{key}')
            for key, setting in backend_cls.parameters.items()]


def model_specs() -> list[ParamSpec]:
    """
    Return every AxisParameters flat name but ``sample_rate`` as the axis node declares it.

    Startup only outside :data:`LIVE_GROUPS` and :data:`LAB_EFFECT_GROUPS`; the lab effects
    are not startup only, since they cannot be switched on at all and the rules say why.
    """
    return [spec.replace(startup_only=not spec.name.startswith(LIVE_GROUPS + LAB_EFFECT_GROUPS))
            for spec in AxisParameters.specs() if spec.name != 'sample_rate']


def axis_schema(backend_name: str, backend_cls: type[AxisBackend]) -> ParameterSchema:
    """Return the axis node's parameters with the backend ``backend_name`` (``backend_cls``)."""
    return ParameterSchema(AXIS_SPECS + [require_homing_spec(backend_cls)]
                           + backend_specs(backend_name, backend_cls) + model_specs(),
                           _axis_rules)


def axis_config(values: Mapping[str, Any]) -> tuple[AxisParameters, LoopLimits]:
    """
    Return the axis model and the loop limits from every parameter's value.

    Raises
    ------
    ParameterError
        With the reason: a lab-model effect switched on (the simulated backend runs the
        ideal plant kernel), what :meth:`AxisParameters.from_flat` or :class:`LoopLimits`
        refuse (travel_min not below travel_max, inconsistent switching limits, ...).

    """
    off = AxisParameters().to_flat()
    flat = {name: values[name] for name in off if name != 'sample_rate'}
    for name, value in flat.items():
        if name.startswith(LAB_EFFECT_GROUPS) and value != off[name]:
            raise ParameterError(
                f"{name}: the axis node simulates the ideal plant; the lab model's "
                f'effects (disturbance, hysteresis, glitch, coupling) run in '
                f'piezoworm_bench --model lab, not here (leave {name} at {off[name]!r})')
    flat['sample_rate'] = values['sample_rate_hz']
    params = AxisParameters.from_flat(flat)
    limits = {name: float(values[name]) for name in LIMIT_NAMES}
    limits['max_jerk'] = jerk_limit(limits['max_jerk'])
    return params, LoopLimits(**limits)


def _axis_rules(values: Mapping[str, Any]) -> str:
    """Check the axis schema's cross-parameter rules: why :func:`axis_config` refuses, or ''."""
    try:
        axis_config(values)
    except (ValueError, TypeError) as exc:   # ParameterError, or a dataclass refusing a type
        return str(exc)
    return ''


# ---------------------------------------------------------------------------- the stage node

#: The axis nodes the stage drives; declared first, since it names the per-axis parameters.
AXES_SPEC = ParamSpec('axes', ['x', 'y'], 'names of the axis nodes (the first is '
                      'StageState.x, the second y); also the joint names of profiles; quote '
                      'them in YAML (a bare y is a boolean)', read_only=True)
#: The stage node's parameters but the per-axis ones.
STAGE_SPECS = [
    ParamSpec('path_speed', 1e-4, 'speed along a ~/path', (1e-9, 0.1), 'm/s'),
    ParamSpec('chunk_period', 0.05, 'period of the streamed trajectory chunks', (0.005, 1.0),
              's'),
    ParamSpec('lookahead', 0.5, 'how far ahead of now the streamed points reach '
              '(>= 2 chunk_period)', (0.02, 10.0), 's'),
    ParamSpec('point_period', 1e-3, 'spacing of the streamed points (<= chunk_period)',
              (1e-4, 0.1), 's'),
    ParamSpec('start_delay', 0.3, 'time from a request to its first motion (the first chunk '
              'keeps at least 0.8 of it as its lead)', (0.01, 2.0), 's'),
    ParamSpec('max_start_delay', 60.0, 'furthest ahead of now a profile may be stamped to '
              'start (header.stamp); a later stamp is refused', (0.0, 3600.0), 's'),
    ParamSpec('state_rate_hz', 50.0, "rate of ~/state; below the axis nodes' (100 Hz), since "
              'only observers take it', (1.0, 1000.0), 'Hz'),
    ParamSpec('idle_rate_hz', 0.0, 'rate of ~/state while the stage rests (no job or homing '
              'for 0.5 s; a change of an axis mode is published at once); 0 = always '
              'state_rate_hz', (0.0, 1000.0), 'Hz'),
    ParamSpec('axis_timeout', 0.45, 'an axis with no state for this long while a job moves '
              'it is lost', (0.01, 60.0), 's'),
    ParamSpec('lone_axis_timeout', 0.35, 'an axis with no state for this long while the '
              'other axes kept reporting is lost sooner (<= axis_timeout)', (0.01, 60.0), 's'),
    ParamSpec('tolerance', 1e-7, "default distance to a job's last point within which it has "
              "arrived; above the axis nodes' move_to tolerance (5e-8 m), since it bounds the "
              "distance in the plane, which both axes' errors make", (1e-9, 1e-3), 'm'),
    ParamSpec('settle_time', 0.05, 'a job succeeds once within tolerance of its last point '
              'this long', (0.0, 10.0), 's'),
    ParamSpec('settle_timeout', 2.0, 'a job aborts if not settled this long after the '
              'planned arrival', (0.01, 60.0), 's'),
    ParamSpec('approach_dwell', 0.2, "hold at a profile's first point after an approach move "
              'before the profile starts', (0.0, 10.0), 's'),
    ParamSpec('pair_tolerance', 0.01, 'largest time offset of paired x/y state samples for '
              'eq. 11 (used only without ~/samples)', (1e-5, 1.0), 's'),
    ParamSpec('plan_tolerance', 1e-6, "a job aborts when an axis' setpoint stays further than "
              "this from the streamed plan (at the states' stamps) for 0.1 s", (1e-10, 1e-3),
              'm'),
    ParamSpec('max_clock_offset', 0.02, 'largest clock offset of an axis (state receipt '
              'minus stamp) the stage accepts jobs with', (1e-4, 1.0), 's'),
]
#: Per-axis parameters, declared as ``<axis>.<name>``. Jobs are refused while one of them
#: lets the stage plan beyond the axis node's own limit of that name.
STAGE_AXIS_SPECS = [
    _limit('max_velocity', 1e-3, (1e-6, 1.0), "of the axis in the stage's plans, at most the "
           "axis node's"),
    _limit('max_acceleration', 1e-2, (1e-6, 100.0), "of the axis in the stage's plans, at "
           "most the axis node's; below its default (0.05 m/s^2), so that the coordinated "
           'plan stays inside what each axis does on its own'),
    _limit('max_jerk', 1.0, (0.0, 1e6), "of the axis in the stage's plans; below the axis "
           "node's default (5.0 m/s^3), as max_acceleration"),
    _limit('travel_min', -0.025, (-1.0, 1.0), '(checked before anything moves), within the '
           "axis node's"),
    _limit('travel_max', 0.025, (-1.0, 1.0), '(checked before anything moves), within the '
           "axis node's"),
]


def stage_axis_specs(axis: str) -> list[ParamSpec]:
    """Return the per-axis parameters of the stage for the axis named ``axis``."""
    return [s.replace(name=f'{axis}.{s.name}', description=f'axis {axis}: {s.description}')
            for s in STAGE_AXIS_SPECS]


def stage_schema(axes: list[str]) -> ParameterSchema:
    """Return the stage node's parameters for ``axes`` (``axes`` itself is declared first)."""
    specs = list(STAGE_SPECS)
    for axis in axes:
        specs += stage_axis_specs(axis)
    return ParameterSchema(specs, _stage_rules(axes))


def _stage_rules(axes: list[str]):
    """Return the cross-parameter rules of the stage's parameters."""
    def rules(v) -> str:
        if v['lookahead'] < 2.0 * v['chunk_period']:
            return (f'lookahead ({v["lookahead"]!r} s) must be at least twice chunk_period '
                    f'({v["chunk_period"]!r} s) so that the axes never run dry')
        if v['lone_axis_timeout'] > v['axis_timeout']:
            return (f'lone_axis_timeout ({v["lone_axis_timeout"]!r} s) must not exceed '
                    f'axis_timeout ({v["axis_timeout"]!r} s)')
        if v['point_period'] > v['chunk_period']:
            return (f'point_period ({v["point_period"]!r} s) must not exceed chunk_period '
                    f'({v["chunk_period"]!r} s)')
        for axis in axes:
            lo, hi = v[f'{axis}.travel_min'], v[f'{axis}.travel_max']
            if not lo < hi:
                return (f'{axis}.travel_min ({lo!r} m) must be below {axis}.travel_max '
                        f'({hi!r} m)')
        return ''
    return rules
