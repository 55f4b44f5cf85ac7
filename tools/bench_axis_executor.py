#!/usr/bin/env python3
"""
Benchmark (not a test): what the axis node's executor costs per message it takes.

    source env.sh && python tools/bench_axis_executor.py [--rate 20] [--seconds 10]

Runs one axis node in this process (simulated backend, its own loop process, the
configuration's defaults) on each of two executors in turn: a ``MultiThreadedExecutor`` (what
``axis_node`` spun before its goals were watched in threads) and rclpy's events executor (what
it and the stage node spin). A peer node
publishes ``~/setpoint`` at ``--rate`` (about the stage's chunk rate per axis, 20 Hz), holding
the axis where it is. For each run it prints the CPU of the executor's spin thread and of the
thread pool that runs the callbacks, per message and as % of one core, and at the end the
medians of ``--repeats`` runs and their ratio.

The multi-threaded executor rebuilds its wait set (every entity of the node: parameter and
lifecycle services, two action servers, the QoS event handlers) each time it wakes, and a
message wakes it three times: the arrival, the take and the callback's end. ROS_DOMAIN_ID
from the environment; DDS stays on this machine (docs/network.md).
"""
import argparse
import os
from pathlib import Path
import statistics
import sys
import threading
import time

from piezoworm_ros.nodes.axis_node import AxisNode
from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.network import configure_dds
from rclpy.executors import MultiThreadedExecutor
from std_msgs.msg import Float64

configure_dds()   # DDS on loopback unless the user's profile says otherwise (read at init)

TICKS = os.sysconf('SC_CLK_TCK')


def thread_cpu() -> dict[int, tuple[str, float]]:
    """Return each thread of this process: (its system name, utime + stime in s)."""
    out = {}
    for task in Path('/proc/self/task').iterdir():
        try:
            fields = (task / 'stat').read_text().rsplit(')', 1)[1].split()
            out[int(task.name)] = ((task / 'comm').read_text().strip(),
                                   (int(fields[11]) + int(fields[12])) / TICKS)
        except OSError:   # a thread that ended meanwhile
            pass
    return out


def run(kind: str, rate: float, seconds: float, index: int) -> tuple[float, float]:
    """Spin a fresh axis node on ``kind``; return its spin thread's and pool's ms a message."""
    with RosOwner() as ros:
        name = f'bench_exec_{index}'
        node = ros.own(AxisNode(context=ros.context,
                                cli_args=['--ros-args', '-r', f'__node:={name}']))
        node.start()
        peer = ros.create_node(f'bench_exec_peer_{index}')
        pub = peer.create_publisher(Float64, f'/{name}/setpoint', 10)
        executor = (MultiThreadedExecutor(num_threads=6, context=ros.context)
                    if kind == 'multi-threaded' else None)
        ros.spin(node, name='bench_spin', executor=executor)
        time.sleep(2.0)   # the node active, its loop running, the peer matched
        spin_ids = {t.native_id for t in threading.enumerate() if t.name == 'bench_spin'}
        position = node.loop.snapshot().setpoint
        before = thread_cpu()
        sent, start = 0, time.monotonic()
        while time.monotonic() - start < seconds:
            pub.publish(Float64(data=position))
            sent += 1
            time.sleep(1.0 / rate)
        after = thread_cpu()
        # the pool's threads start with its first callback, maybe within the window
        pool_ids = {t.native_id for t in threading.enumerate()
                    if t.name.startswith('ThreadPoolExecutor')}
    spin = sum(after[t][1] - before[t][1] for t in spin_ids if t in after and t in before)
    pool = sum(after[t][1] - before.get(t, ('', 0.0))[1] for t in pool_ids if t in after)
    return 1e3 * spin / sent, 1e3 * pool / sent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--rate', type=float, default=20.0, help='messages per second (Hz)')
    ap.add_argument('--seconds', type=float, default=10.0, help='measured window per run, s')
    ap.add_argument('--repeats', type=int, default=3, help='runs per executor, alternated')
    args = ap.parse_args()
    if not (args.rate > 0.0 and args.seconds > 0.0 and args.repeats >= 1):
        ap.error('--rate and --seconds must be > 0, --repeats >= 1')
    figures: dict[str, list[float]] = {'multi-threaded': [], 'events': []}
    load = os.getloadavg()[0]
    for k in range(args.repeats):
        for kind in figures:
            spin, pool = run(kind, args.rate, args.seconds, 2 * k + (kind == 'events'))
            figures[kind].append(spin + pool)
            print(f'{kind:15s} run {k + 1}: spin thread {spin:.3f} ms, callback pool '
                  f'{pool:.3f} ms per message; {(spin + pool) * args.rate / 10:.2f} % of one '
                  f'core at {args.rate:g} Hz')
    mt, ev = (statistics.median(figures[k]) for k in ('multi-threaded', 'events'))
    print(f'median per message: multi-threaded {mt:.3f} ms, events {ev:.3f} ms '
          f'(ratio {mt / ev:.1f}); {os.cpu_count()} CPUs, load average {load:.2f} (1 min)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
