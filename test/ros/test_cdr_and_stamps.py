"""
The counts read from a message's CDR bytes match the message; a malformed stamp is refused.

Serialized by rclpy itself, with frame ids and joint names of every length modulo 4 (the
alignment the reader has to get right).
"""
from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from numpy.testing import assert_array_equal
from piezoworm_ros.ros.cdr import (path_points, path_pose_count, read_joint_trajectory,
                                   trajectory_counts)
from piezoworm_ros.ros.stamps import checked_seconds
import pytest
from rclpy.serialization import serialize_message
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
