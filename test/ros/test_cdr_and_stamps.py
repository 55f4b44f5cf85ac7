"""
The fields read from a message's CDR bytes match the message; a malformed stamp is refused.

Serialized by rclpy itself, with frame ids and joint names of every length modulo 4 (the
alignment the reader has to get right); the messages written as bytes are read by rclpy.
"""
from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import PoseStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Path
import numpy as np
from numpy.testing import assert_array_equal
from piezoworm_interfaces.msg import AxisSamples, AxisState, StageState
from piezoworm_ros.ros.cdr import (axis_samples_bytes, axis_state_bytes, joint_state_bytes,
                                   joint_trajectory_bytes, path_points, path_pose_count,
                                   read_axis_samples, read_axis_state, read_joint_trajectory,
                                   read_one_joint_points, stage_state_bytes, trajectory_counts)
from piezoworm_ros.ros.stamps import checked_seconds
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

pytestmark = pytest.mark.unit


@pytest.mark.parametrize('frame_id', ['', 'a', 'ab', 'abc', 'stage'])
@pytest.mark.parametrize('n', [0, 1, 7])
def test_the_counts_read_from_the_bytes_are_the_messages(frame_id, n):
    path = Path()
    path.header.frame_id = frame_id
    path.poses = [PoseStamped() for _ in range(n)]
    assert path_pose_count(serialize_message(path)) == n
    traj = JointTrajectory()
    traj.header.frame_id = frame_id
    traj.joint_names = ['x', 'yy', 'zzz', 'wwww'][:n % 5]
    traj.points = [JointTrajectoryPoint(positions=[0.0]) for _ in range(n)]
    assert trajectory_counts(serialize_message(traj), 4) == (len(traj.joint_names), n)


def test_too_many_joint_names_stop_the_reading_and_a_truncated_message_is_refused():
    traj = JointTrajectory(joint_names=[f'j{k}' for k in range(100)])
    assert trajectory_counts(serialize_message(traj), 2) == (100, 0)
    data = serialize_message(Path(poses=[PoseStamped()]))
    with pytest.raises(ValueError, match='truncated'):
        path_pose_count(data[:12])


def test_a_stamp_with_a_second_or_more_of_nanoseconds_is_refused():
    assert checked_seconds(Time(sec=2, nanosec=999_999_999), 'stamp') == pytest.approx(3.0)
    with pytest.raises(ValueError, match=r'header.stamp.nanosec must be in \[0, 1e9\), got '
                                         r'1000000000'):
        checked_seconds(Time(sec=1, nanosec=1_000_000_000), 'header.stamp')
    with pytest.raises(KeyError, match='time_from_start.nanosec'):
        checked_seconds(Duration(sec=0, nanosec=4_000_000_000), 'time_from_start', KeyError)


@pytest.mark.parametrize('frame_id', ['', 'a', 'ab', 'abc', 'stage'])
def test_the_fields_read_from_the_bytes_are_the_messages(frame_id):
    traj = JointTrajectory(joint_names=['x', 'yy'][:len(frame_id) % 3])
    traj.header.frame_id = frame_id
    traj.header.stamp = Time(sec=-3, nanosec=17)
    traj.points = [JointTrajectoryPoint(positions=[1e-6 * k, -2.5], velocities=[1.0] * (k % 2),
                                        accelerations=[float('nan')] * (k % 3), effort=[3.0],
                                        time_from_start=Duration(sec=k, nanosec=7 * k))
                   for k in range(5)]
    back = read_joint_trajectory(serialize_message(traj))
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (-3, 17)
    assert back.header.frame_id == frame_id and back.joint_names == traj.joint_names
    assert len(back.points) == len(traj.points)
    for sent, got in zip(traj.points, back.points):
        for field in ('positions', 'velocities', 'accelerations', 'effort'):
            assert_array_equal(getattr(got, field), getattr(sent, field))
        assert (got.time_from_start.sec, got.time_from_start.nanosec) == (
            sent.time_from_start.sec, sent.time_from_start.nanosec)
    path = Path()
    path.header.frame_id = frame_id
    path.poses = [PoseStamped() for _ in range(4)]
    for k, pose in enumerate(path.poses):
        pose.header.frame_id = 'f' * k
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = k * 1e-9, -float(k), 5.0
        pose.pose.orientation.w = 0.5
    assert path_points(serialize_message(path)) == [(k * 1e-9, -float(k)) for k in range(4)]


def test_a_truncated_message_is_refused_by_the_field_readers_or_read_whole():
    # rclpy's buffer may run past the message's last field: a cut there loses nothing
    traj = JointTrajectory(joint_names=['x'], points=[JointTrajectoryPoint(positions=[1.0])])
    path = Path(poses=[PoseStamped()])
    for reader, data in ((read_joint_trajectory, serialize_message(traj)),
                         (path_points, serialize_message(path))):
        whole = repr(reader(data))
        refused = 0
        for cut in range(len(data)):
            try:
                assert repr(reader(data[:cut])) == whole, cut
            except ValueError:
                refused += 1
        assert refused >= 40, refused


# ---------------------------------------------------------------------------- written
_names = st.text(alphabet='xyzé_0', max_size=6)
_floats = st.floats(allow_nan=False, width=64)
_stamps = st.integers(min_value=0, max_value=(2**31 - 1) * 10**9)


@settings(max_examples=60, deadline=None)
@given(stamp=_stamps, axis=_names, values=st.lists(_floats, min_size=6, max_size=6),
       engaged=st.integers(0, 2), switches=st.integers(0, 2**32 - 1), mode=st.integers(0, 4),
       fault=_names, homed=st.booleans(), stop=st.tuples(st.integers(0, 2**31 - 1),
                                                         st.integers(0, 10**9 - 1)))
def test_an_axis_state_written_as_bytes_is_the_message_rclpy_reads(
        stamp, axis, values, engaged, switches, mode, fault, homed, stop):
    data = axis_state_bytes(stamp, axis, *values, engaged, switches, mode, fault, homed, stop)
    msg = deserialize_message(data, AxisState)
    assert (msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, msg.header.frame_id,
            msg.axis) == (stamp, axis, axis)
    assert [msg.position, msg.setpoint, msg.error, msg.velocity, msg.extender_signal,
            msg.clamp_signal] == values
    assert (msg.engaged_clamp, msg.switch_count, msg.mode, msg.fault, msg.homed,
            (msg.stop_stamp.sec, msg.stop_stamp.nanosec)) == (engaged, switches, mode, fault,
                                                              homed, stop)
    read = read_axis_state(serialize_message(msg))   # and read back from rclpy's bytes
    assert (read.header.stamp.sec, read.header.stamp.nanosec) == divmod(stamp, 10**9)
    assert (read.axis, read.position, read.setpoint, read.mode, read.fault, read.homed) == (
        axis, values[0], values[1], mode, fault, homed)
    assert (read.stop_stamp.sec, read.stop_stamp.nanosec) == stop


@settings(max_examples=60, deadline=None)
@given(stamp=_stamps, frame_id=_names, values=st.lists(_floats, min_size=9, max_size=9),
       mode=st.integers(0, 4), fault=_names)
def test_a_stage_state_written_as_bytes_is_the_message_rclpy_reads(stamp, frame_id, values,
                                                                   mode, fault):
    msg = StageState(mode=mode, fault=fault)
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10**9)
    msg.header.frame_id = frame_id
    (msg.x, msg.y, msg.setpoint_x, msg.setpoint_y, msg.error_x, msg.error_y,
     msg.tracking_error, msg.rms_error, msg.progress) = values
    # compared as messages: rclpy's own bytes leave the alignment padding unwritten
    assert deserialize_message(stage_state_bytes(stamp, frame_id, values, mode, fault),
                               StageState) == msg


@settings(max_examples=40, deadline=None)
@given(stamp=_stamps, name=_names, position=_floats, velocity=_floats)
def test_a_joint_state_written_as_bytes_is_the_message_rclpy_reads(stamp, name, position,
                                                                   velocity):
    msg = deserialize_message(joint_state_bytes(stamp, name, position, velocity), JointState)
    assert (msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, msg.header.frame_id,
            list(msg.name), list(msg.position), list(msg.velocity), list(msg.effort)) == (
        stamp, '', [name], [position], [velocity], [])


@settings(max_examples=40, deadline=None)
@given(axis=_names, n=st.integers(0, 9), first_index=st.integers(0, 2**64 - 1),
       gap=st.integers(0, 2**32 - 1), homed=st.booleans(), data=st.data())
def test_axis_samples_written_as_bytes_are_the_message_rclpy_reads_and_read_back(
        axis, n, first_index, gap, homed, data):
    arrays = [np.array(data.draw(st.lists(_floats, min_size=n, max_size=n)))
              for _ in range(5)]
    engaged = np.arange(n, dtype=np.uint8) % 3
    raw = axis_samples_bytes(7 * 10**9 + 5, axis, 6 * 10**9 + 9, 1e-4, first_index, gap, 3,
                             homed, 11, *arrays, engaged)
    msg = deserialize_message(raw, AxisSamples)
    assert (msg.header.frame_id, msg.axis, msg.first_sample_time.nanosec, msg.sample_period,
            msg.first_index, msg.gap, msg.mode, msg.homed, msg.switch_count) == (
        axis, axis, 9, 1e-4, first_index, gap, 3, homed, 11)
    for name, values in zip(('position', 'setpoint', 'error', 'extender_signal',
                             'clamp_signal'), arrays):
        assert_array_equal(np.array(getattr(msg, name)), values)
    assert_array_equal(np.array(msg.engaged_clamp, dtype=np.uint8), engaged)
    for source in (raw, serialize_message(msg)):
        read = read_axis_samples(source)
        assert (read.first_index, read.gap, read.homed, read.header.stamp.nanosec) == (
            first_index, gap, homed, 5)
        assert_array_equal(read.error, arrays[2])
        assert_array_equal(read.engaged_clamp, engaged)
        head = read_axis_samples(source, arrays=False)
        assert head.gap == gap and not hasattr(head, 'error')


@pytest.mark.parametrize('frame_id', ['', 'a', 'ab', 'abc', 'stage'])
@pytest.mark.parametrize('n', [0, 1, 2, 51])
def test_a_trajectory_written_as_bytes_is_the_message_rclpy_reads(frame_id, n):
    positions = 1e-3 * np.sin(np.arange(n))
    offsets = np.arange(n, dtype=np.int64) * 1_700_000_003
    raw = joint_trajectory_bytes(1798 * 10**6 * 10**9 + 11, frame_id, 'x', positions, offsets)
    msg = deserialize_message(raw, JointTrajectory)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id,
            list(msg.joint_names), len(msg.points)) == (1798 * 10**6, 11, frame_id, ['x'], n)
    for k, point in enumerate(msg.points):
        assert list(point.positions) == [positions[k]]
        assert not (point.velocities or point.accelerations or point.effort)
        assert point.time_from_start.sec * 10**9 + point.time_from_start.nanosec == offsets[k]


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_the_axis_readers_refuse_malformed_bytes_with_a_value_error_only(data):
    for read in (read_axis_state, read_axis_samples):
        try:
            read(b'\x00\x01\x00\x00' + data)
        except ValueError:
            pass


@pytest.mark.parametrize('frame_id', ['', 'a', 'ab', 'abc', 'stage'])
@pytest.mark.parametrize('n', [0, 1, 3])
def test_one_position_points_are_read_as_arrays_any_other_form_is_left_to_the_full_reader(
        frame_id, n):
    positions = [1e-6 * k - 3e-4 for k in range(n)]
    offsets = [k * 1_250_000_001 for k in range(n)]
    traj = JointTrajectory(joint_names=['x'])
    traj.header.frame_id = frame_id
    traj.header.stamp = Time(sec=12, nanosec=34)
    traj.points = [JointTrajectoryPoint(positions=[p], time_from_start=Duration(
        sec=t // 10**9, nanosec=t % 10**9)) for p, t in zip(positions, offsets)]
    for data in (serialize_message(traj),
                 joint_trajectory_bytes(12 * 10**9 + 34, frame_id, 'x', positions, offsets)):
        read = read_one_joint_points(data)
        if read is None:   # the first position padded: only where the names end so
            assert n and full_reader_agrees(data, positions, offsets)
            continue
        assert (read.header.stamp.sec, read.header.stamp.nanosec, read.header.frame_id,
                read.joint_names) == (12, 34, frame_id, ['x'])
        assert read.positions.tolist() == positions
        assert read.time_from_start.tolist() == offsets
    if n:
        traj.points[-1].velocities = [0.0]
        assert read_one_joint_points(serialize_message(traj)) is None
        traj.points[-1].velocities = []
        traj.points[0].positions = [0.0, 1.0]
        assert read_one_joint_points(serialize_message(traj)) is None


def full_reader_agrees(data, positions, offsets):
    full = read_joint_trajectory(data)
    return ([p.positions[0] for p in full.points] == positions and [
        p.time_from_start.sec * 10**9 + p.time_from_start.nanosec for p in full.points]
        == offsets)


def test_the_stages_chunks_take_the_array_path():
    data = joint_trajectory_bytes(5 * 10**9, 'stage', 'y', np.zeros(51),
                                  np.arange(51) * 1_000_000)
    assert read_one_joint_points(data) is not None
