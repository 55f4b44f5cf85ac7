#!/usr/bin/env python3
"""
Benchmark (not a test): what the axes' message traffic alone costs on this machine.

    source env.sh && python tools/bench_dds_floor.py [--seconds 20] [--observers 1]

The ROS interface fixes how many messages the stage's axes send: each axis ``~/state`` at
``state_rate_hz`` (100 Hz) and ``~/samples`` at ``samples_rate_hz`` (50 Hz, 200 samples
each), taken by the stage and by the bench's separate age subscriber. This bench starts
processes that do only that, with no control loop, no planning and no decoding: two
"axes" publish bytes of the real messages' sizes (``cdr.axis_state_bytes``,
``cdr.axis_samples_bytes``) from a paced thread, a "stage" and ``--observers`` other
subscribers take them raw on the events executor and count them. It prints each process'
CPU (utime + stime, % of one core) and the messages received: the floor under
``make bench-axis`` and ``make bench-device`` on the same transport (the package's Fast DDS
profile, UDP on loopback: piezoworm_ros.ros.network).
"""
import argparse
import os
from pathlib import Path
import subprocess
import sys
import time

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_axis_nodes import cpu_seconds  # noqa: E402
import numpy as np  # noqa: E402
from piezoworm_interfaces.msg import AxisSamples, AxisState  # noqa: E402
from piezoworm_ros.ros import cdr  # noqa: E402
from piezoworm_ros.ros.context import ros_context  # noqa: E402
from piezoworm_ros.ros.network import configure_dds  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

AXES = ('x', 'y')
STATE_RATE = 100.0     # Hz, the axis node's state_rate_hz
SAMPLES_RATE = 50.0    # Hz, its samples_rate_hz
SAMPLE_RATE = 10_000.0


def run_axis(name: str, seconds: float) -> int:
    """Publish an axis' ~/state and ~/samples at the node's rates, as bytes, for ``seconds``."""
    with ros_context() as ros:
        node = ros.create_node(f'floor_{name}')
        state_pub = node.create_publisher(AxisState, f'/{name}/state', 10)
        samples_pub = node.create_publisher(AxisSamples, f'/{name}/samples', 100)
        ros.spin(node)
        per_message = int(SAMPLE_RATE / SAMPLES_RATE)
        zeros = np.zeros(per_message)
        clamps = np.zeros(per_message, dtype=np.uint8)
        period = 1.0 / STATE_RATE
        start = time.monotonic()
        k = 0
        while time.monotonic() - start < seconds:
            stamp = time.time_ns()
            state_pub.publish(cdr.axis_state_bytes(stamp, name, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                   1, 0, 1, '', True, (0, 0)))
            if k % round(STATE_RATE / SAMPLES_RATE) == 0:
                samples_pub.publish(cdr.axis_samples_bytes(
                    stamp, name, stamp, 1.0 / SAMPLE_RATE, k * per_message, 0, 1, True, 0,
                    zeros, zeros, zeros, zeros, zeros, clamps))
            k += 1
            time.sleep(max(0.0, start + k * period - time.monotonic()))
    return 0


def run_subscriber(name: str, seconds: float) -> int:
    """Take both axes' ~/state and ~/samples raw for ``seconds``; print the counts."""
    counts = {f'{a} {kind}': 0 for a in AXES for kind in ('state', 'samples')}
    latest = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT,
                        history=HistoryPolicy.KEEP_LAST)
    every = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE,
                       history=HistoryPolicy.KEEP_LAST)
    with ros_context() as ros:
        node = ros.create_node(f'floor_{name}')

        def count(key):
            def cb(data):
                counts[key] += 1
            return cb
        for a in AXES:   # the stage's QoS (nodes/stage_axes.py)
            node.create_subscription(AxisState, f'/{a}/state', count(f'{a} state'), latest,
                                     raw=True)
            node.create_subscription(AxisSamples, f'/{a}/samples', count(f'{a} samples'),
                                     every, raw=True)
        executor = ros.executor(node)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    print(' '.join(f'{k}={v}' for k, v in counts.items()), flush=True)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--seconds', type=float, default=20.0, help='measured window, s')
    ap.add_argument('--observers', type=int, default=1,
                    help='subscribers besides the stage (the bench has its age subscriber)')
    ap.add_argument('--role', choices=('axis', 'subscriber'), help=argparse.SUPPRESS)
    ap.add_argument('--name', help=argparse.SUPPRESS)
    args = ap.parse_args()
    configure_dds()
    if args.role == 'axis':
        return run_axis(args.name, args.seconds)
    if args.role == 'subscriber':
        return run_subscriber(args.name, args.seconds)
    settle, span = 4.0, args.seconds
    total = settle + span + 2.0
    names = ['stage'] + [f'observer{i}' for i in range(args.observers)]
    procs = {}
    for name in names:
        procs[name] = subprocess.Popen([sys.executable, __file__, '--role', 'subscriber',
                                        '--name', name, '--seconds', str(total + 1.0)],
                                       stdout=subprocess.PIPE, text=True)
    for a in AXES:
        procs[f'axis {a}'] = subprocess.Popen([sys.executable, __file__, '--role', 'axis',
                                               '--name', a, '--seconds', str(total)])
    time.sleep(settle)   # started and matched
    cpu0 = {n: cpu_seconds(p.pid) for n, p in procs.items()}
    t0 = time.monotonic()
    time.sleep(span)
    elapsed = time.monotonic() - t0
    cpu1 = {n: cpu_seconds(p.pid) for n, p in procs.items()}
    outputs = {n: procs[n].communicate(timeout=60.0)[0].strip() for n in names}
    for p in procs.values():
        p.wait(timeout=30.0)
    load = os.getloadavg()[0]
    share = {n: 100.0 * (cpu1[n] - cpu0[n]) / elapsed for n in procs}
    print(f"the axes' messages alone, {elapsed:.1f} s, {os.cpu_count()} CPUs, load average "
          f'{load:.2f} (1 min); per axis {STATE_RATE:g} Hz ~/state, {SAMPLES_RATE:g} Hz '
          f'~/samples ({int(SAMPLE_RATE / SAMPLES_RATE)} samples), to the stage and '
          f'{args.observers} observer(s)')
    print('  CPU (% of one core) ' + ', '.join(f'{n} {v:.1f}' for n, v in share.items()))
    nodes = sum(v for n, v in share.items() if n == 'stage' or n.startswith('axis'))
    print(f'  the two axes and the stage together {nodes:.1f} %, everything '
          f'{sum(share.values()):.1f} %')
    for n in names:
        print(f'  {n} received (whole run): {outputs[n]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
