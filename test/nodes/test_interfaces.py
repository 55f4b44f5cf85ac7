"""Every piezoworm_interfaces type constructs and survives serialization round trips."""
import importlib
import math

from piezoworm_interfaces.action import FollowProfile, Home, MoveAxis, MoveStage
from piezoworm_interfaces.msg import AxisSamples, AxisState, StageState
import pytest
from rclpy.serialization import deserialize_message, serialize_message

pytestmark = pytest.mark.unit

ACTIONS = {'MoveAxis': MoveAxis, 'MoveStage': MoveStage, 'FollowProfile': FollowProfile,
           'Home': Home}


def _action_types():
    """(id, class) for each action's Goal/Result/Feedback and its internal types."""
    out = []
    for name, action in ACTIONS.items():
        impl = action.Impl
        out += [
            (name + '.Goal', action.Goal),
            (name + '.Result', action.Result),
            (name + '.Feedback', action.Feedback),
            (name + '.SendGoal.Request', impl.SendGoalService.Request),
            (name + '.SendGoal.Response', impl.SendGoalService.Response),
            (name + '.GetResult.Request', impl.GetResultService.Request),
            (name + '.GetResult.Response', impl.GetResultService.Response),
            (name + '.FeedbackMessage', impl.FeedbackMessage),
        ]
    return out


ALL_TYPES = [('AxisState', AxisState), ('AxisSamples', AxisSamples),
             ('StageState', StageState)] + _action_types()

# Fields the issue requires (a type may add more): name -> ROS type.
F, U8, U32, S, B = 'double', 'uint8', 'uint32', 'string', 'boolean'
REQUIRED_FIELDS = {
    AxisState: {'header': 'std_msgs/Header', 'axis': S, 'position': F, 'setpoint': F, 'error': F,
                'velocity': F, 'extender_signal': F, 'clamp_signal': F, 'engaged_clamp': U8,
                'switch_count': U32, 'mode': U8, 'fault': S, 'homed': B},
    AxisSamples: {'header': 'std_msgs/Header', 'axis': S,
                  'first_sample_time': 'builtin_interfaces/Time', 'sample_period': F,
                  'first_index': 'uint64', 'gap': U32, 'position': 'sequence<double>',
                  'setpoint': 'sequence<double>', 'error': 'sequence<double>',
                  'extender_signal': 'sequence<double>', 'clamp_signal': 'sequence<double>',
                  'engaged_clamp': 'sequence<uint8>'},
    StageState: {'header': 'std_msgs/Header', 'x': F, 'y': F, 'setpoint_x': F, 'setpoint_y': F,
                 'error_x': F, 'error_y': F, 'tracking_error': F, 'rms_error': F, 'progress': F,
                 'mode': U8, 'fault': S},
    MoveAxis.Goal: {'target': F, 'max_velocity': F, 'tolerance': F, 'settle_time': F},
    MoveAxis.Result: {'success': B, 'final_position': F, 'final_error': F, 'elapsed': F,
                      'message': S},
    MoveAxis.Feedback: {'position': F, 'error': F, 'remaining': F},
    MoveStage.Goal: {'x': F, 'y': F, 'max_velocity': F, 'tolerance': F},
    MoveStage.Result: {'success': B, 'final_x': F, 'final_y': F, 'final_error': F, 'elapsed': F,
                       'message': S},
    MoveStage.Feedback: {'x': F, 'y': F, 'remaining': F},
    FollowProfile.Goal: {'profile': 'trajectory_msgs/JointTrajectory'},
    FollowProfile.Result: {'success': B, 'rms_error': F, 'max_error': F, 'duration': F,
                           'samples': U32, 'message': S},
    FollowProfile.Feedback: {'progress': F, 'tracking_error': F, 'rms_error': F},
    Home.Goal: {'direction': 'int8', 'max_velocity': F},
    Home.Result: {'success': B, 'index_position': F, 'message': S},
    Home.Feedback: {'position': F},
}

INT_TYPES = {'uint8', 'int8', 'uint16', 'int16', 'uint32', 'int32', 'uint64', 'int64',
             'octet', 'char'}
FLOAT_TYPES = {'double', 'float'}


def _msg_class(ros_type):
    pkg, name = ros_type.split('/')
    return getattr(importlib.import_module(pkg + '.msg'), name)


def fill(msg, seed=1):
    """Set every field of ``msg`` (recursively) to a non-default value; return msg."""
    for i, (name, typ) in enumerate(msg.get_fields_and_field_types().items()):
        k = seed + i + 1
        current = getattr(msg, name)
        if typ in FLOAT_TYPES:
            value = k * 1.25e-6 + 0.5
        elif typ in INT_TYPES:
            value = k % 4 + 1
        elif typ == 'boolean':
            value = True
        elif typ == 'string':
            value = '%s-%d' % (name, k)
        elif typ.endswith(']') and '[' in typ:  # fixed array, e.g. uint8[16] (UUID)
            n = int(typ[typ.index('[') + 1:-1])
            value = [(k + j) % 250 + 1 for j in range(n)]
        elif typ == 'sequence<string>':
            value = ['x', 'y']
        elif typ.startswith('sequence<') and typ[9:-1] in FLOAT_TYPES:
            value = [k * 1e-6, -k * 2e-6]
        elif typ.startswith('sequence<') and typ[9:-1] in INT_TYPES:
            value = [k % 4 + 1, (k + 1) % 4 + 1]
        elif typ.startswith('sequence<'):
            cls = _msg_class(typ[9:-1])
            value = [fill(cls(), seed=k + 10 * j) for j in range(2)]
        elif '/' in typ:
            value = fill(type(current)(), seed=k)
        else:
            raise AssertionError('fill(): unhandled type %r of %s' % (typ, name))
        setattr(msg, name, value)
    return msg


def assert_fields_equal(a, b, path=''):
    """Field-by-field equality, recursively, with a readable failure path."""
    assert type(a) is type(b), path
    for name, typ in a.get_fields_and_field_types().items():
        va, vb = getattr(a, name), getattr(b, name)
        where = path + '.' + name
        if '/' in typ and not typ.startswith('sequence<'):
            assert_fields_equal(va, vb, where)
        elif typ.startswith('sequence<') and '/' in typ:
            assert len(va) == len(vb), where
            for j, (ea, eb) in enumerate(zip(va, vb)):
                assert_fields_equal(ea, eb, '%s[%d]' % (where, j))
        else:
            if hasattr(va, '__len__') and not isinstance(va, str):
                va, vb = list(va), list(vb)
            assert va == vb, (where, va, vb)


@pytest.mark.parametrize('cls', [c for _, c in ALL_TYPES], ids=[n for n, _ in ALL_TYPES])
def test_round_trip_default_and_filled(cls):
    default = cls()
    back = deserialize_message(serialize_message(default), cls)
    assert back == default

    msg = fill(cls())
    assert msg != cls(), 'fill() must change every type away from its defaults'
    data = serialize_message(msg)
    back = deserialize_message(data, cls)
    assert_fields_equal(msg, back, cls.__name__)
    assert back == msg
    # A second round trip gives the same message and length. Not the same bytes: CDR's
    # alignment padding is left uninitialised by the serializer (the same AxisState
    # serialized 3000 times gave two byte strings, differing only at padding offsets).
    again = serialize_message(back)
    assert len(again) == len(data)
    assert deserialize_message(again, cls) == msg


@pytest.mark.parametrize('cls', list(REQUIRED_FIELDS), ids=lambda c: c.__qualname__)
def test_required_fields_and_types(cls):
    have = cls.get_fields_and_field_types()
    for name, typ in REQUIRED_FIELDS[cls].items():
        assert name in have, '%s lacks field %s' % (cls.__name__, name)
        assert have[name] == typ, '%s.%s is %s, not %s' % (cls.__name__, name, have[name], typ)


def test_construct_with_keywords():
    s = AxisState(axis='y', position=2e-6, setpoint=2.5e-6, error=0.5e-6, velocity=-1e-5,
                  extender_signal=9.5, clamp_signal=0.5, engaged_clamp=AxisState.CLAMP_NU,
                  switch_count=7, mode=AxisState.MODE_MOVING, fault='encoder lost')
    assert (s.axis, s.switch_count, s.mode, s.fault) == ('y', 7, 3, 'encoder lost')
    t = StageState(x=1e-3, y=-2e-3, setpoint_x=1.1e-3, setpoint_y=-2e-3, error_x=1e-4,
                   error_y=0.0, tracking_error=1e-4, rms_error=5e-5, progress=0.5,
                   mode=StageState.MODE_PROFILE)
    assert math.isclose(t.tracking_error, math.hypot(t.error_x, t.error_y))
    g = MoveAxis.Goal(target=1e-6, max_velocity=1e-4, tolerance=1e-9, settle_time=0.1)
    assert g.settle_time == 0.1
    assert MoveStage.Goal(x=1.0, y=2.0).y == 2.0
    fp = FollowProfile.Goal()
    fp.profile.joint_names = ['x', 'y']
    assert list(fp.profile.joint_names) == ['x', 'y']


def test_axis_state_constants():
    assert (AxisState.CLAMP_NC, AxisState.CLAMP_NU, AxisState.CLAMP_SWITCHING) == (0, 1, 2)
    assert (AxisState.MODE_DISABLED, AxisState.MODE_HOLDING, AxisState.MODE_TRACKING,
            AxisState.MODE_MOVING, AxisState.MODE_FAULT) == (0, 1, 2, 3, 4)


def test_stage_state_constants():
    assert (StageState.MODE_IDLE, StageState.MODE_HOLDING, StageState.MODE_MOVING,
            StageState.MODE_PROFILE, StageState.MODE_FAULT) == (0, 1, 2, 3, 4)
