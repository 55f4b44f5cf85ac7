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
environment. Goals go through :class:`piezoworm_ros.lab.client.StageClient`, whose node also
carries the soak's ``/diagnostics`` subscription and ``/stage/profile`` publisher.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import threading
import time
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'tools'))

from bench_stage_timing import rss_mb  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
import numpy as np  # noqa: E402
from piezoworm_ros.lab.client import (  # noqa: E402
    StageClient, StageClientError, trajectory_from_arrays)
from piezoworm_ros.lab.launch_free import stage_node_set  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

CONFIG = REPO / 'config' / 'stage.yaml'
POSITION_TOLERANCE = 100e-9   # m, a success ends with both axes this close to the last point
POINT_RATE = 1000.0           # Hz, points of the random profiles


class Client:
    """The soak's StageClient, the stage's diagnostics and the ``/stage/profile`` publisher."""

    def __init__(self) -> None:
        # the axis states come from the StageClient (stage.state()); the subscription and
        # the publisher live on its node, spun by its thread
        self.stage = StageClient(timeout=30.0, node_name='stage_soak')
        self.lock = threading.Lock()
        self.diag = {}
        self.stage.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.profile_pub = self.stage.node.create_publisher(JointTrajectory, '/stage/profile',
                                                            10)

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            if st.name.startswith('stage'):
                with self.lock:
                    self.diag = {v.key: v.value for v in st.values}

    def setpoints(self) -> tuple[float, float]:
        """Return the axes' latest setpoints, m: a pair x, y."""
        axes = self.stage.state().axes
        return axes['x'].setpoint, axes['y'].setpoint

    def until(self, predicate: Callable[[], object], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        self.stage.close()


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


def at_last_point(client, last) -> str:
    """'' if both axes hold ``last`` (setpoint exact, position within tolerance), else why."""
    time.sleep(0.05)
    axes = client.stage.state().axes
    states = [axes[a] for a in 'xy']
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
        t, pos = random_profile(rng, client.setpoints())
        profile = trajectory_from_arrays(t, pos[:, 0], pos[:, 1])
        via = 'action' if k % 2 == 0 else 'topic'
        time.sleep(1.2)   # /diagnostics (1 Hz) now counts the previous job: the baseline
        if via == 'action':
            try:   # bounded by the profile's duration + 30 s (then the goal is canceled)
                res = client.stage.follow(profile)
            except StageClientError as exc:
                res = exc.result   # the stage's answer; None if there was none
            if res is None:
                ok, why = False, ''
            elif res.status == 'rejected':   # the stage's reason, from its ~/refusals
                ok, why = False, f'rejected: {res.message}'
            else:
                ok, why = res.success, res.message
                if ok:
                    why += f' (samples {res.samples})'
        else:
            with client.lock:
                done_before = client.diag.get('jobs done')
                abort_before = client.diag.get('last abort', '')
                refusal_before = client.diag.get('last refusal', '')
            client.profile_pub.publish(profile)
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
            client.stage.move_to_async(target, target)   # not waited for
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

    nodes = stage_node_set(CONFIG, log_dir=REPO / 'demo_out' / 'soak_logs')
    nodes.start()
    client = Client()
    try:
        client.stage.wait_ready(10.0)
        client.until(lambda: client.diag, 10.0)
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
