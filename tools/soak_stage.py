"""
Soaks of the stage node against live axis nodes: random profiles and a long idle RSS watch.

    python tools/soak_stage.py profiles [--count 50] [--seed 1]
    python tools/soak_stage.py rss [--minutes 15] [--warmup 60]

``profiles``: ``count`` random smooth profiles back to back, alternately through
``/stage/follow_profile`` and ``/stage/profile``. After every success both axes must hold the
profile's last point (setpoint exactly, position within 100 nm); every failure must say why.
Prints one line per profile and the counts.

``rss``: the stage's resident set size every 10 s over ``minutes`` after ``warmup`` s, while a
move is sent every 30 s; prints the figures and the change from the first to the last.

Starts x, y and the stage (config/stage.yaml) as processes; ROS_DOMAIN_ID from the
environment.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import threading
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'tools'))

from bench_stage_timing import rss_mb  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
import numpy as np  # noqa: E402
from piezoworm_interfaces.action import FollowProfile, MoveStage  # noqa: E402
from piezoworm_interfaces.msg import AxisState, StageState  # noqa: E402
from piezoworm_ros.action_client import ActionClient  # noqa: E402
from piezoworm_ros.launch_free import NodeSet  # noqa: E402
from piezoworm_ros.ros_time import to_duration  # noqa: E402
import rclpy  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

CONFIG = REPO / 'config' / 'stage.yaml'
POSITION_TOLERANCE = 100e-9   # m, a success ends with both axes this close to the last point
POINT_RATE = 1000.0           # Hz, points of the random profiles


class Client:
    """States, stage state and diagnostics seen by the soak."""

    def __init__(self) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('stage_soak', context=self.context)
        self.lock = threading.Lock()
        self.axis = {}
        self.stage = None
        self.diag = {}
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        for a in 'xy':
            self.node.create_subscription(AxisState, f'/{a}/state',
                                          lambda m, a=a: self._set_axis(a, m), qos)
        self.node.create_subscription(StageState, '/stage/state', self._set_stage, 10)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.profile_pub = self.node.create_publisher(JointTrajectory, '/stage/profile', 10)
        self.follow = ActionClient(self.node, FollowProfile, '/stage/follow_profile')
        self.move = ActionClient(self.node, MoveStage, '/stage/move_to')
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        threading.Thread(target=self.executor.spin, daemon=True).start()

    def _set_axis(self, a, m):
        with self.lock:
            self.axis[a] = m

    def _set_stage(self, m):
        with self.lock:
            self.stage = m

    def _on_diag(self, msg):
        for st in msg.status:
            if st.name.startswith('stage'):
                with self.lock:
                    self.diag = {v.key: v.value for v in st.values}

    def until(self, predicate, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.01)
        return False

    def wait(self, future, timeout=60.0):
        return future.result() if self.until(future.done, timeout) else None

    def close(self):
        self.follow.destroy()
        self.move.destroy()
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


def random_profile(rng, start) -> tuple[np.ndarray, np.ndarray]:
    """Build a smooth closed-form profile from ``start`` (at rest at both ends): times, (N, 2)."""
    f = rng.uniform(0.3, 1.0)
    periods = int(rng.integers(1, 3))
    duration = periods / f
    t = np.arange(0.0, duration + 0.5 / POINT_RATE, 1.0 / POINT_RATE)
    t[-1] = duration
    amp = rng.uniform(1e-6, 80e-6, size=2) * rng.choice([-1.0, 1.0], size=2)
    phase = 2 * np.pi * f * t
    offset = rng.uniform(-200e-6, 200e-6, size=2)
    x = start[0] + offset[0] + amp[0] * (1 - np.cos(phase)) / 2
    y = start[1] + offset[1] + amp[1] * np.sin(phase) * np.sin(phase / (2 * periods))
    return t, np.column_stack([x, y])


def trajectory(t, pos) -> JointTrajectory:
    msg = JointTrajectory(joint_names=['x', 'y'])
    msg.points = [JointTrajectoryPoint(positions=[float(p[0]), float(p[1])],
                                       time_from_start=to_duration(float(ti)))
                  for ti, p in zip(t, pos)]
    return msg


def at_last_point(client, last) -> str:
    """'' if both axes hold ``last`` (setpoint exact, position within tolerance), else why."""
    time.sleep(0.05)
    with client.lock:
        states = [client.axis[a] for a in 'xy']
    problems = []
    for a, st, value in zip('xy', states, last):
        if abs(st.setpoint - value) > 1e-12:
            problems.append(f'{a} setpoint {st.setpoint:.9g} m, last point {value:.9g} m')
        elif abs(st.position - value) > POSITION_TOLERANCE:
            problems.append(f'{a} position {st.position:.9g} m, {st.position - value:+.3g} m '
                            f'from the last point')
    return '; '.join(problems)


def run_profiles(client, count: int, seed: int) -> int:
    rng = np.random.default_rng(seed)
    counts = {'success': 0, 'success off the last point': 0, 'failure with a reason': 0,
              'failure without a reason': 0}
    for k in range(count):
        with client.lock:
            start = (client.axis['x'].setpoint, client.axis['y'].setpoint)
        t, pos = random_profile(rng, start)
        via = 'action' if k % 2 == 0 else 'topic'
        time.sleep(1.2)   # /diagnostics (1 Hz) now counts the previous job: the baseline
        if via == 'action':
            handle = client.wait(client.follow.send_goal_async(
                FollowProfile.Goal(profile=trajectory(t, pos))))
            if handle is None or not handle.accepted:
                time.sleep(1.1)
                ok, why = False, f'rejected: {client.diag.get("last refusal", "")}'
            else:
                res = client.wait(handle.get_result_async(), t[-1] + 30.0)
                ok = res is not None and res.result.success
                why = res.result.message if res is not None else ''
                if ok:
                    why += f' (samples {res.result.samples})'
        else:
            with client.lock:
                done_before = client.diag.get('jobs done')
                abort_before = client.diag.get('last abort', '')
                refusal_before = client.diag.get('last refusal', '')
            client.profile_pub.publish(trajectory(t, pos))
            finished = client.until(lambda: client.diag.get('jobs done') != done_before,
                                    t[-1] + 30.0)
            with client.lock:
                last_abort = client.diag.get('last abort', '')
                refusal = client.diag.get('last refusal', '')
            ok = finished and last_abort == abort_before
            why = '' if ok else (last_abort if last_abort != abort_before else
                                 refusal if refusal != refusal_before else '')
        if ok:
            off = at_last_point(client, pos[-1])
            key = 'success off the last point' if off else 'success'
            why = off or why
        else:
            key = 'failure with a reason' if why else 'failure without a reason'
        counts[key] += 1
        print(f'{k:2d} {via:6s} {t[-1]:.2f} s: {key}: {why}', flush=True)
    print('counts: ' + ', '.join(f'{k} {v}' for k, v in counts.items()))
    return 0 if counts['success off the last point'] == counts['failure without a reason'] == 0 \
        else 1


def run_rss(client, pid: int, minutes: float, warmup: float) -> int:
    time.sleep(warmup)
    figures = []
    t0 = time.monotonic()
    k = 0
    next_move = t0
    while time.monotonic() - t0 < minutes * 60.0:
        if time.monotonic() >= next_move:
            target = 1e-4 if k % 2 == 0 else 0.0
            client.move.send_goal_async(MoveStage.Goal(x=target, y=target))
            k += 1
            next_move += 30.0
        figures.append((time.monotonic() - t0, rss_mb(pid)))
        print(f'{figures[-1][0]:7.1f} s  RSS {figures[-1][1]:.2f} MB', flush=True)
        time.sleep(10.0)
    first, last = figures[0][1], figures[-1][1]
    print(f'RSS {first:.2f} -> {last:.2f} MB ({100 * (last / first - 1):+.2f} %) over '
          f'{minutes:g} min after {warmup:g} s warm-up; {k} moves sent')
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    sub = ap.add_subparsers(dest='what', required=True)
    p = sub.add_parser('profiles')
    p.add_argument('--count', type=int, default=50)
    p.add_argument('--seed', type=int, default=1)
    r = sub.add_parser('rss')
    r.add_argument('--minutes', type=float, default=15.0)
    r.add_argument('--warmup', type=float, default=60.0)
    args = ap.parse_args()

    nodes = NodeSet(log_dir=REPO / 'demo_out' / 'soak_logs')
    for a in 'xy':
        nodes.add('axis_node', a, params_file=CONFIG)
    nodes.add('stage_node', 'stage', params_file=CONFIG,
              ready_when=lambda m: m.mode == StageState.MODE_HOLDING)
    nodes.start()
    client = Client()
    try:
        client.until(lambda: len(client.axis) == 2 and client.diag, 10.0)
        assert client.follow.wait_for_server(timeout_sec=10.0)
        if args.what == 'profiles':
            rc = run_profiles(client, args.count, args.seed)
        else:
            rc = run_rss(client, nodes['stage'].proc.pid, args.minutes, args.warmup)
    finally:
        client.close()
        print(f'exit statuses {nodes.stop()}')
    return rc


if __name__ == '__main__':
    sys.exit(main())
