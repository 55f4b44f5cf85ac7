"""
Age of the axes' ``~/state`` and ``~/samples`` at a separate subscriber and in the stage.

Starts x, y and the stage (config/stage.yaml) as processes, optionally runs profiles through
``/stage/follow_profile`` meanwhile, and prints for each axis the age (receipt time minus the
stamp of the newest sample) median / p99 / max, the largest gap between states, and the
stage's own figures from ``/diagnostics`` (ages of what it received and what its job steps
used, clock offset), and the CPU time of the stage process (idle and during profiles). The
profiles go through :class:`piezoworm_ros.lab.client.StageClient`, made once the idle figures are
taken (its own subscriptions would be load on this process while they are measured).

    python tools/bench_stage_timing.py [--seconds 20] [--axis-rate 200] [--profiles 3]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import sys
import threading
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
import numpy as np  # noqa: E402
from piezoworm_interfaces.msg import AxisSamples, AxisState  # noqa: E402
from piezoworm_ros.core.planning.paper_profiles import regime_profile  # noqa: E402
from piezoworm_ros.lab.client import StageClient, StageClientError  # noqa: E402
from piezoworm_ros.lab.launch_free import stage_node_set  # noqa: E402
from piezoworm_ros.ros.context import RosOwner  # noqa: E402
from piezoworm_ros.ros.stamps import seconds  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

CONFIG = REPO / 'config' / 'stage.yaml'


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, s."""
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def rss_mb(pid: int) -> float:
    """Resident set size of a process, MB."""
    with open(f'/proc/{pid}/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    return float('nan')


def stats(values) -> str:
    if not values:
        return 'none'
    a = np.asarray(values) * 1e3
    return f'median {np.median(a):.2f} ms, p99 {np.percentile(a, 99):.2f} ms, max {a.max():.1f} ms'


class Timing:
    """What the bench receives: the axes' state and sample ages, state gaps, stage diagnostics."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.ages = {a: [] for a in 'xy'}
        self.sample_ages = {a: [] for a in 'xy'}
        self.last_rx = dict.fromkeys('xy')
        self.gaps = dict.fromkeys('xy', 0.0)
        self.diag = {}

    def subscribe(self, node, qos) -> None:
        """Subscribe ``node`` to both axes' state and samples and to ``/diagnostics``."""
        for a in 'xy':
            node.create_subscription(AxisState, f'/{a}/state',
                                     lambda m, a=a: self.on_state(a, m), qos)
            node.create_subscription(AxisSamples, f'/{a}/samples',
                                     lambda m, a=a: self.on_samples(a, m), qos)
        node.create_subscription(DiagnosticArray, '/diagnostics', self.on_diag, 10)

    def on_state(self, a, msg) -> None:
        now = time.time()
        with self.lock:
            self.ages[a].append(now - seconds(msg.header.stamp))
            if self.last_rx[a] is not None:
                self.gaps[a] = max(self.gaps[a], now - self.last_rx[a])
            self.last_rx[a] = now

    def on_samples(self, a, msg) -> None:
        with self.lock:
            self.sample_ages[a].append(time.time() - seconds(msg.header.stamp))

    def on_diag(self, msg) -> None:
        for st in msg.status:
            if st.name.startswith('stage'):
                with self.lock:
                    self.diag.update({v.key: v.value for v in st.values})


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--seconds', type=float, default=20.0, help='idle measurement, s')
    ap.add_argument('--axis-rate', type=float, default=200.0, help='axis state rate, Hz')
    ap.add_argument('--profiles', type=int, default=3, help='um circles run after idling')
    args = ap.parse_args()

    rate = {'state_rate_hz': args.axis_rate}
    nodes = stage_node_set(CONFIG, axis_parameters={'x': rate, 'y': rate},
                           log_dir=REPO / 'demo_out' / 'timing_logs')
    timing = Timing()
    stage = None
    nodes.start()
    try:
        with RosOwner() as ros:   # the node, its executor and the context destroyed in order
            node = ros.create_node('stage_timing')
            qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
            timing.subscribe(node, qos)
            ros.spin(node, events=False)
            pid = nodes['stage'].proc.pid
            time.sleep(2.0)
            measure_idle(args, timing, pid)
            if args.profiles:
                stage = StageClient(timeout=60.0, node_name='stage_timing_driver')
                stage.wait_ready(10.0)
                measure_profiles(args, timing, stage, pid)
            time.sleep(1.2)
            with timing.lock:
                for key, value in sorted(timing.diag.items()):
                    if 'age' in key or 'offset' in key or 'gaps' in key:
                        print(f'stage diagnostics: {key}: {value}')
    finally:
        if stage is not None:
            stage.close()
        print(f'exit statuses {nodes.stop()}')
    return 0


def measure_idle(args, timing: Timing, pid: int) -> None:
    """Print the stage's CPU and RSS and the axes' ages and gaps over ``--seconds`` at rest."""
    with timing.lock:
        for a in 'xy':
            timing.ages[a].clear()
            timing.gaps[a] = 0.0
    c0, t0, m0 = cpu_seconds(pid), time.monotonic(), rss_mb(pid)
    time.sleep(args.seconds)
    idle_cpu = (cpu_seconds(pid) - c0) / (time.monotonic() - t0)
    print(f'stage idle: CPU {idle_cpu * 100:.1f} % of a core over {args.seconds:g} s, '
          f'RSS {m0:.1f} -> {rss_mb(pid):.1f} MB')
    with timing.lock:
        for a in 'xy':
            print(f'{a} idle: state age at a separate subscriber {stats(timing.ages[a])}; '
                  f'largest gap {timing.gaps[a] * 1e3:.1f} ms; samples age '
                  f'{stats(timing.sample_ages[a])}')
            timing.ages[a].clear()
            timing.sample_ages[a].clear()
            timing.gaps[a] = 0.0


def measure_profiles(args, timing: Timing, stage, pid: int) -> None:
    """Run ``--profiles`` um circles; print the stage's CPU and the axes' ages meanwhile."""
    c0, t0 = cpu_seconds(pid), time.monotonic()
    for k in range(args.profiles):
        axes = stage.state().axes
        x0, y0 = axes['x'].setpoint, axes['y'].setpoint
        t, x, y = regime_profile(10e-6, 1000.0)
        try:
            print(f'profile {k}: {stage.follow((t, x0 + x, y0 + y)).message}')
        except StageClientError as exc:   # rejected (the stage's reason), aborted
            print(f'profile {k}: {exc}')
    busy_cpu = (cpu_seconds(pid) - c0) / (time.monotonic() - t0)
    print(f'stage during profiles: CPU {busy_cpu * 100:.1f} % of a core')
    with timing.lock:
        for a in 'xy':
            print(f'{a} during profiles: state age {stats(timing.ages[a])}; largest gap '
                  f'{timing.gaps[a] * 1e3:.1f} ms; samples age {stats(timing.sample_ages[a])}')


if __name__ == '__main__':
    sys.exit(main())
