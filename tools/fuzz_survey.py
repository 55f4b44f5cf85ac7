"""
The hostile-user survey again: bad numbers, sizes, stamps and fields against a simulated stage.

    python tools/fuzz_survey.py [--random 300] [--seed 1]

Starts x, y and the stage (config/stage.yaml) as processes, then sends the survey's cases
(tiny and non-finite velocities to ``/stage/move_to``, ``/stage/home``, ``/x/move_to`` and
``/x/home``; profiles stamped a day ahead and at 2^31 - 1 s; velocities, accelerations and
efforts of the wrong length or NaN; ``nanosec`` >= 1e9; a path and a profile of 100,000
points) and ``--random`` goals and messages drawn from the same kinds with hostile numbers.
Each is classified: *refused* (rejected or aborted at once, with a reason), *accepted* (then
stopped after ``--run`` s), *aborted* (with a reason), *empty reason* (a refusal or an abort
that says nothing), *no answer*, *crash* (a node process died; the set is restarted).
Prints the counts, and each empty reason, no answer and crash. ROS_DOMAIN_ID from the
environment.
"""

from __future__ import annotations

import argparse
from collections import Counter
import math
from pathlib import Path as FilePath
import random
import sys
import threading
import time

REPO = FilePath(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from geometry_msgs.msg import PoseStamped  # noqa: E402
from nav_msgs.msg import Path  # noqa: E402
from piezoworm_interfaces.action import Home, MoveAxis  # noqa: E402
from piezoworm_interfaces.msg import StageState  # noqa: E402
from piezoworm_ros.lab.client import StageClient, StageClientError  # noqa: E402
from piezoworm_ros.lab.launch_free import stage_node_set  # noqa: E402
from piezoworm_ros.ros.action_client import ActionClient  # noqa: E402
from piezoworm_ros.ros.stamps import to_duration, to_time  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

CONFIG = REPO / 'config' / 'stage.yaml'
ANSWER = 20.0     # s: the longest a goal or a message may go unanswered
HOSTILE = [0.0, -0.0, 1e-300, 1e-200, 5e-324, 1e-10, 1e-9, -1e-3, math.nan, math.inf,
           -math.inf, 1e308, 1e-6, 1e-4, 1e-3, 2e-3]


class Fuzzer:
    """The client, the topics and the axis' actions; one case at a time."""

    def __init__(self, run: float) -> None:
        self.run = run
        self.client = StageClient(timeout=ANSWER, node_name='fuzz_survey')
        self.client.wait_ready(60.0)
        node = self.client.node
        self.profile_pub = node.create_publisher(JointTrajectory, '/stage/profile', 10)
        self.path_pub = node.create_publisher(Path, '/stage/path', 10)
        self.lock = threading.Lock()
        self.refusals: list[tuple[float, str]] = []
        self.stage_mode = StageState.MODE_IDLE
        node.create_subscription(String, '/stage/refusals', self._on_refusal, 50)
        node.create_subscription(StageState, '/stage/state', self._on_stage, 10)
        self.x_move = ActionClient(node, MoveAxis, '/x/move_to')
        self.x_home = ActionClient(node, Home, '/x/home')
        time.sleep(1.0)   # the topics matched

    def _on_refusal(self, msg) -> None:
        with self.lock:
            self.refusals.append((time.monotonic(), msg.data))

    def _on_stage(self, msg) -> None:
        with self.lock:
            self.stage_mode = msg.mode

    def here(self) -> tuple[float, float]:
        axes = self.client.state().axes
        return axes['x'].setpoint, axes['y'].setpoint

    def close(self) -> None:
        self.client.close()

    # ------------------------------------------------------------------ stage goals
    def stage_goal(self, start) -> tuple[str, str]:
        """Run a StageClient call: (class, message)."""
        try:
            job = start()
        except StageClientError as exc:
            return self._error(exc)
        try:
            job.wait_accepted(ANSWER)
        except StageClientError as exc:
            return self._error(exc)
        end = time.monotonic() + self.run
        while time.monotonic() < end and not job.done():
            time.sleep(0.02)
        if not job.done():
            self.client.stop(ANSWER)
        try:
            res = job.result(ANSWER)
            return 'accepted', res.message
        except StageClientError as exc:
            if exc.result is None:
                return 'no answer', str(exc)
            if exc.result.status in ('aborted', 'canceled') and 'stopped by ~/stop' in \
                    exc.result.message:
                return 'accepted', exc.result.message
            return self._error(exc)

    @staticmethod
    def _error(exc: StageClientError) -> tuple[str, str]:
        res = exc.result
        if res is None:
            return 'no answer', str(exc)
        if res.status == 'rejected':
            return ('refused' if res.message else 'empty reason'), res.message
        reason = res.message.split(': ', 1)[-1] if res.message else ''
        if not reason.strip():
            return 'empty reason', res.message
        return ('refused' if res.message.startswith('refused') else 'aborted'), res.message

    # ------------------------------------------------------------------ axis goals
    def axis_goal(self, client, goal) -> tuple[str, str]:
        if not client.wait_for_server(timeout_sec=ANSWER):
            return 'no answer', 'no server'
        handle = self._wait(client.send_goal_async(goal))
        if handle is None:
            return 'no answer', 'no goal response'
        if not handle.accepted:
            return 'refused', 'rejected'
        future = handle.get_result_async()
        end = time.monotonic() + self.run
        while time.monotonic() < end and not future.done():
            time.sleep(0.02)
        if not future.done():
            self._wait(handle.cancel_goal_async())
        res = self._wait(future)
        if res is None:
            return 'no answer', 'no result'
        message = res.result.message
        reason = message.split(': ', 1)[-1]
        if not reason.strip():
            return 'empty reason', message
        if res.result.success or message.startswith('canceled'):
            return 'accepted', message
        return ('refused' if message.startswith('refused') else 'aborted'), message

    @staticmethod
    def _wait(future, timeout: float = ANSWER):
        end = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > end:
                return None
            time.sleep(0.005)
        return future.result()

    # ------------------------------------------------------------------ topics
    def topic(self, pub, make, what: str) -> tuple[str, str]:
        """Publish ``make()``; a refusal naming ``what`` or a job running, within ANSWER."""
        msg = make()   # built before the clock starts: a large one takes a while here
        sent = time.monotonic()
        pub.publish(msg)
        end = sent + ANSWER
        while time.monotonic() < end:
            with self.lock:
                texts = [t for s, t in self.refusals if s >= sent and t.startswith(what)]
                mode = self.stage_mode
            if texts:
                reason = texts[-1][len(what) + 2:]
                return ('refused' if reason.strip() else 'empty reason'), texts[-1]
            if mode in (StageState.MODE_MOVING, StageState.MODE_PROFILE):
                time.sleep(self.run)
                self.client.stop(ANSWER)
                return 'accepted', f'{what} ran'
            time.sleep(0.01)
        return 'no answer', f'{what}: neither refused nor run'


def profile(here, n=3, duration=1.0, names=('x', 'y')) -> JointTrajectory:
    msg = JointTrajectory(joint_names=list(names))
    for k in range(n):
        t = duration * k / max(1, n - 1)
        msg.points.append(JointTrajectoryPoint(positions=[here[0], here[1]],
                                               time_from_start=to_duration(t)))
    return msg


def corrupt(msg: JointTrajectory, rng: random.Random, case: str) -> JointTrajectory:
    """Spoil one optional field of ``msg`` as the survey did."""
    points = msg.points
    value = rng.choice(HOSTILE)
    if case == 'velocities length':
        for p in points:
            p.velocities = [0.0] * rng.choice([1, 3])
    elif case == 'velocities on half':
        for p in points[::2]:
            p.velocities = [0.0, 0.0]
    elif case == 'accelerations':
        for p in points:
            p.accelerations = [0.0, value]
    elif case == 'effort':
        for p in points:
            p.effort = [value, 0.0]
    elif case == 'time_from_start nanosec':
        points[-1].time_from_start.nanosec = rng.randrange(1_000_000_000, 2 ** 32)
    elif case == 'header nanosec':
        msg.header.stamp.sec = int(time.time())
        msg.header.stamp.nanosec = rng.randrange(1_000_000_000, 2 ** 32)
    elif case == 'stamp ahead':
        msg.header.stamp = to_time(rng.choice([time.time() + 86400.0, 2.0 ** 31 - 1,
                                               time.time() + 61.0]))
    elif case == 'position':
        points[-1].positions = [value, points[-1].positions[1]]
    return msg


def path(here, n, rng: random.Random | None = None) -> Path:
    msg = Path()
    msg.poses = [PoseStamped() for _ in range(n)]
    for k, pose in enumerate(msg.poses):
        if rng is None:   # a 1 nm zigzag
            pose.pose.position.x = here[0] + 1e-9 * (k % 2)
            pose.pose.position.y = here[1] + 1e-9 * k
        else:
            pose.pose.position.x = here[0] + rng.uniform(-1e-3, 1e-3)
            pose.pose.position.y = here[1] + rng.uniform(-1e-3, 1e-3)
    return msg


CORRUPTIONS = ['velocities length', 'velocities on half', 'accelerations', 'effort',
               'time_from_start nanosec', 'header nanosec', 'stamp ahead', 'position']


def survey_cases(f: Fuzzer):
    """Yield the survey's own cases: (name, callable returning (class, message))."""
    rng = random.Random(0)
    for v in (1e-300, 1e-200, 5e-324, 1e-10, math.nan, math.inf, -1e-3):
        yield (f'stage move_to v={v!r}', lambda v=v: f.stage_goal(
            lambda: f.client.move_to_async(f.here()[0] + 1e-6, f.here()[1], max_velocity=v)))
        yield (f'stage home v={v!r}',
               lambda v=v: f.stage_goal(lambda: f.client.home_async(max_velocity=v)))
        yield (f'x move_to v={v!r}', lambda v=v: f.axis_goal(
            f.x_move, MoveAxis.Goal(target=f.here()[0] + 1e-6, max_velocity=v)))
        yield (f'x home v={v!r}', lambda v=v: f.axis_goal(f.x_home, Home.Goal(max_velocity=v)))
    for case in CORRUPTIONS:
        yield (f'follow_profile {case}', lambda case=case: f.stage_goal(
            lambda: f.client.follow_async(corrupt(profile(f.here()), rng, case))))
        yield (f'profile topic {case}', lambda case=case: f.topic(
            f.profile_pub, lambda: corrupt(profile(f.here()), rng, case), '~/profile message'))
    yield ('path of 100000 poses (zigzag)', lambda: f.topic(
        f.path_pub, lambda: path(f.here(), 100_000), '~/path message'))
    yield ('path of 100000 random poses', lambda: f.topic(
        f.path_pub, lambda: path(f.here(), 100_000, rng), '~/path message'))
    yield ('profile topic of 100000 points', lambda: f.topic(
        f.profile_pub, lambda: profile(f.here(), 100_000, 100.0), '~/profile message'))


def random_cases(f: Fuzzer, count: int, seed: int):
    rng = random.Random(seed)
    for k in range(count):
        kind = rng.choice(['stage move', 'stage home', 'x move', 'x home', 'follow',
                           'profile topic', 'path topic'])
        v, w = rng.choice(HOSTILE), rng.choice(HOSTILE)
        if kind == 'stage move':
            yield (f'{k}: stage move v={v!r} dx={w!r}', lambda v=v, w=w: f.stage_goal(
                lambda: f.client.move_to_async(f.here()[0] + w, f.here()[1], max_velocity=v)))
        elif kind == 'stage home':
            yield (f'{k}: stage home v={v!r}', lambda v=v: f.stage_goal(
                lambda: f.client.home_async(max_velocity=v)))
        elif kind == 'x move':
            yield (f'{k}: x move v={v!r} dx={w!r}', lambda v=v, w=w: f.axis_goal(
                f.x_move, MoveAxis.Goal(target=f.here()[0] + w, max_velocity=v)))
        elif kind == 'x home':
            yield (f'{k}: x home v={v!r}', lambda v=v: f.axis_goal(
                f.x_home, Home.Goal(max_velocity=v)))
        elif kind in ('follow', 'profile topic'):
            case = rng.choice(CORRUPTIONS)
            n = rng.randrange(2, 50)

            def make(case=case, n=n):
                return corrupt(profile(f.here(), n, rng.uniform(0.1, 2.0)), rng, case)
            if kind == 'follow':
                yield (f'{k}: follow {case} n={n}',
                       lambda make=make: f.stage_goal(lambda: f.client.follow_async(make())))
            else:
                yield (f'{k}: profile topic {case} n={n}', lambda make=make: f.topic(
                    f.profile_pub, make, '~/profile message'))
        else:
            n = rng.choice([0, 1, 2, 5, 1000, 10_001, 20_000])
            yield (f'{k}: path topic n={n}', lambda n=n: f.topic(
                f.path_pub, lambda: path(f.here(), n, rng), '~/path message'))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--random', type=int, default=300, help='random cases')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--run', type=float, default=1.0,
                        help='s an accepted goal runs before it is stopped')
    parser.add_argument('--ready-timeout', type=float, default=180.0,
                        help='s a node may take to start (numba compiles on first use)')
    args = parser.parse_args(argv)
    nodes = stage_node_set(CONFIG, ready_timeout=args.ready_timeout)
    counts: Counter = Counter()
    notes = []
    fuzzer = None
    try:
        nodes.start()
        fuzzer = Fuzzer(args.run)
        cases = list(survey_cases(fuzzer)) + list(random_cases(fuzzer, args.random, args.seed))
        for name, run in cases:
            try:
                kind, message = run()
            except Exception as exc:   # the tool's own trouble is counted, not hidden
                kind, message = 'no answer', f'{type(exc).__name__}: {exc}'
            dead = [n.name for n in nodes.nodes if not n.running]
            if dead:
                kind, message = 'crash', f'{dead} died: {message}'
                fuzzer.close()
                nodes.stop()
                for n in nodes.nodes:
                    n.proc = None
                nodes.start()
                fuzzer = Fuzzer(args.run)
            counts[kind] += 1
            if kind in ('empty reason', 'no answer', 'crash'):
                notes.append(f'{name}: {kind}: {message}')
            print(f'{kind:12s} {name}: {message[:110]}', flush=True)
    finally:
        if fuzzer is not None:
            fuzzer.close()
        nodes.stop()
    print('\n'.join(notes))
    print(f'{sum(counts.values())} cases: ' + ', '.join(
        f'{counts[k]} {k}' for k in ('accepted', 'refused', 'aborted', 'empty reason',
                                     'no answer', 'crash')))
    return 0 if not notes else 1


if __name__ == '__main__':
    sys.exit(main())
