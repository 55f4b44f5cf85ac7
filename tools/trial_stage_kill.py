"""
Stage kills mid-profile: how long after a SIGKILL of the stage node the axes still move.

    python tools/trial_stage_kill.py [--trials 20] [--duration 3.0] [--kill-after 1.0]

Starts x, y and the stage (config/stage.yaml) as processes, then per trial: a diagonal ramp
profile of ``duration`` s through ``/stage/follow_profile`` (StageClient), the stage killed
with SIGKILL ``kill-after`` s after the axes start moving, the axes' ``~/state`` watched for
``lookahead`` + 2.5 s after the kill, the stage started again. Per trial and axis: the time
from the kill to the axis' last setpoint change (its state stamps against the kill's wall
time) and the distance its setpoint travelled after the kill. Prints one line per trial, the
distribution and how many trials froze within ``lookahead`` + 50 ms (the documented bound).
ROS_DOMAIN_ID from the environment.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import threading
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
from piezoworm_interfaces.msg import AxisState  # noqa: E402
from piezoworm_ros.lab.client import StageClient  # noqa: E402
from piezoworm_ros.lab.launch_free import stage_node_set  # noqa: E402
from piezoworm_ros.ros.context import RosOwner  # noqa: E402
from piezoworm_ros.ros.stamps import seconds  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

CONFIG = REPO / 'config' / 'stage.yaml'
LOOKAHEAD = 0.5     # s, config/stage.yaml
MARGIN = 0.05       # s over the lookahead the documented bound allows
AXES = ('x', 'y')


class Watch:
    """The axis states with their stamps, in a context of its own."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.states: dict[str, list] = {a: [] for a in AXES}
        self.ros = RosOwner()
        try:
            self.node = self.ros.create_node('trial_stage_kill_watch')
            qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
            for a in AXES:
                self.node.create_subscription(AxisState, f'/{a}/state',
                                              lambda m, a=a: self._on_state(a, m), qos)
            self.ros.spin(self.node, name='trial_stage_kill_watch')
        except BaseException:
            self.ros.close()   # what was made, destroyed in order
            raise

    def _on_state(self, axis: str, msg: AxisState) -> None:
        with self.lock:
            self.states[axis].append((seconds(msg.header.stamp), msg.setpoint, time.time()))

    def series(self, axis: str, since: float) -> np.ndarray:
        """(stamp, setpoint, receipt) rows of ``axis`` stamped at or after ``since``."""
        with self.lock:
            rows = [r for r in self.states[axis] if r[0] >= since]
        return np.array(rows).reshape(-1, 3)

    def setpoint(self, axis: str) -> float:
        with self.lock:
            return self.states[axis][-1][1]

    def wait(self, predicate, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > end:
                raise RuntimeError(f'no {what} within {timeout:g} s')
            time.sleep(0.01)

    def close(self) -> None:
        self.ros.close()


def after_kill(rows: np.ndarray, killed: float) -> tuple[float, float, float]:
    """
    Measure one axis after the kill.

    Returns (s from the kill to the last setpoint change, setpoint travel after the kill
    (m), the largest state delay (receipt minus stamp, s) after the kill).
    """
    if rows.shape[0] < 2:
        return 0.0, 0.0, 0.0
    moving = np.flatnonzero(np.abs(np.diff(rows[:, 1])) > 0.0)
    last = rows[moving[-1] + 1, 0] if moving.size else rows[0, 0]
    return (float(max(0.0, last - killed)), float(abs(rows[-1, 1] - rows[0, 1])),
            float(np.max(rows[:, 2] - rows[:, 0])))


def trial(k: int, nodes, watch: Watch, duration: float, kill_after: float) -> dict:
    """One profile and one kill; the stage is started again before it returns."""
    sign = 1.0 if k % 2 == 0 else -1.0
    x0, y0 = watch.setpoint('x'), watch.setpoint('y')
    t = np.linspace(0.0, duration, int(duration * 1000) + 1)
    xs, ys = x0 + sign * 300e-6 * t / duration, y0 + sign * 150e-6 * t / duration
    client = StageClient(timeout=30.0, node_name='trial_stage_kill_client')
    try:
        client.wait_ready(30.0)
        job = client.follow_async((t, xs, ys)).wait_accepted(30.0)
        watch.wait(lambda: abs(watch.setpoint('x') - x0) > 2e-6, 10.0, 'motion')
        time.sleep(kill_after)
        if job.done():
            raise RuntimeError(f'trial {k}: the job ended before the kill: {job.result(1.0)}')
        nodes['stage'].proc.kill()
        killed = time.time()
        time.sleep(LOOKAHEAD + 2.5)
    finally:
        client.close()
    out = {'trial': k}
    for a in AXES:
        out[a] = after_kill(watch.series(a, killed - 0.01), killed)
    nodes['stage'].proc.wait(5.0)
    nodes['stage'].proc = None
    nodes.start()              # the stage again, ready once it holds
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--trials', type=int, default=20)
    parser.add_argument('--duration', type=float, default=3.0, help='profile length, s')
    parser.add_argument('--kill-after', type=float, default=1.0,
                        help='s after the motion starts')
    parser.add_argument('--ready-timeout', type=float, default=180.0,
                        help='s a node may take to start (numba compiles on first use)')
    args = parser.parse_args(argv)
    # the clock check is no part of this trial; on a loaded machine it may refuse a profile
    nodes = stage_node_set(CONFIG, stage_parameters={'max_clock_offset': 1.0},
                           ready_timeout=args.ready_timeout)
    watch = None
    results = []
    try:
        nodes.start()
        watch = Watch()
        watch.wait(lambda: all(watch.states[a] for a in AXES), 30.0, 'axis states')
        for k in range(args.trials):
            try:
                r = trial(k, nodes, watch, args.duration, args.kill_after)
            except Exception as exc:   # a trial that could not run is said, not counted
                print(f'trial {k + 1:2d}: not run: {exc}', flush=True)
                if not nodes['stage'].running:
                    nodes['stage'].proc = None
                    nodes.start()
                continue
            results.append(r)
            print(f'trial {k + 1:2d}: ' + '  '.join(
                f'{a} frozen {r[a][0] * 1e3:5.0f} ms after the kill, travelled '
                f'{r[a][1] * 1e6:6.2f} um, states up to {r[a][2] * 1e3:4.0f} ms late'
                for a in AXES), flush=True)
    finally:
        if watch is not None:
            watch.close()
        nodes.stop()
    if not results:
        return 1
    frozen = np.array([max(r[a][0] for a in AXES) for r in results])
    travel = np.array([max(r[a][1] for a in AXES) for r in results])
    bound = LOOKAHEAD + MARGIN
    within = int(np.sum(frozen <= bound))
    print(f'time from kill to both axes frozen, ms: min {frozen.min() * 1e3:.0f}, median '
          f'{np.median(frozen) * 1e3:.0f}, max {frozen.max() * 1e3:.0f}')
    print(f'largest travel after the kill, um: min {travel.min() * 1e6:.2f}, median '
          f'{np.median(travel) * 1e6:.2f}, max {travel.max() * 1e6:.2f}')
    print(f'frozen within lookahead + {MARGIN * 1e3:.0f} ms ({bound * 1e3:.0f} ms): '
          f'{within} of {len(results)}')
    return 0 if within == len(results) else 1


if __name__ == '__main__':
    sys.exit(main())
