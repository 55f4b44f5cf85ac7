#!/usr/bin/env python3
"""Benchmark (not a test): two axis nodes (x and y) live on this machine.

    source env.sh && python tools/bench_axis_nodes.py [--seconds 60]    (or: make bench-axis)

Starts the installed ``axis_node`` twice (``-r __node:=x`` and ``-r __node:=y``), then for
``--seconds`` drives both axes with alternating 1 mm and 10 mm moves (``~/move_to``) and
reports, per node: achieved control rate against the nominal 10 kHz, late batches and the
worst lateness (from ``/diagnostics``), ``~/state`` rate, move_to latency from sending the
goal to the first motion of the slide (first ``~/state`` whose position left the start by
more than 50 nm), time of the 1 mm and 10 mm moves (goal sent to result), and CPU per node
(utime + stime from ``/proc/<pid>/stat`` over the measured window).
DDS stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).
"""
import argparse
import os
import statistics
import sys
import threading
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from piezoworm_ros.action_client import ActionClient  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402

from piezoworm_interfaces.action import MoveAxis  # noqa: E402
from piezoworm_interfaces.msg import AxisState  # noqa: E402
from piezoworm_ros.launch_free import NodeProcess  # noqa: E402

AXES = ('x', 'y')
TICKS = os.sysconf('SC_CLK_TCK')


def cpu_seconds(pid):
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS   # utime + stime


class Axis:
    def __init__(self, node, name):
        self.name = name
        self.lock = threading.Lock()
        self.state = None
        self.state_count = 0
        self.diag = {}
        self.latencies, self.moves = [], {1e-3: [], 10e-3: []}
        self.failures = []
        self.window, self.measuring, self.diag0 = [], False, None
        self.watch = None          # (start position, sent time, result list)
        node.create_subscription(AxisState, f'/{name}/state', self.on_state, 100)
        self.client = ActionClient(node, MoveAxis, f'/{name}/move_to')

    def on_state(self, msg):
        with self.lock:
            self.state = msg
            self.state_count += 1
            w = self.watch
            if w is not None and abs(msg.position - w[0]) > 50e-9:
                self.latencies.append(time.monotonic() - w[1])
                self.watch = None

    def move(self, distance, sign):
        with self.lock:
            start = self.state.position
        sent = time.monotonic()
        with self.lock:
            self.watch = (start, sent)
        fut = self.client.send_goal_async(MoveAxis.Goal(target=start + sign * distance))
        while not fut.done():
            time.sleep(0.001)
        handle = fut.result()
        res = handle.get_result_async()
        while not res.done():
            time.sleep(0.002)
        r = res.result().result
        if r.success:
            self.moves[distance].append(time.monotonic() - sent)
        else:
            self.failures.append(r.message)

    def drive(self, stop):
        k = 0
        while not stop.is_set():
            distance = 1e-3 if k % 2 == 0 else 10e-3
            self.move(distance, 1.0 if (k // 2) % 2 == 0 else -1.0)
            k += 1


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--seconds', type=float, default=60.0)
    args = ap.parse_args()
    procs = [NodeProcess('axis_node', a) for a in AXES]
    for p in procs:
        p.start()
    rclpy.init()
    node = rclpy.create_node('bench_axis_nodes')
    axes = {a: Axis(node, a) for a in AXES}

    def on_diag(msg):
        for st in msg.status:
            if st.hardware_id in axes:
                a = axes[st.hardware_id]
                a.diag = {kv.key: kv.value for kv in st.values}
                if a.measuring:
                    if a.diag0 is None:
                        a.diag0 = a.diag
                    a.window.append(float(a.diag.get('worst_lateness_last_s_ms', 0.0)))
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    executor = MultiThreadedExecutor(num_threads=3)
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    try:
        for p in procs:
            p.wait_ready()
        for a in axes.values():
            a.client.wait_for_server(timeout_sec=10.0)
            while a.state is None:
                time.sleep(0.01)
        time.sleep(1.0)
        stop = threading.Event()
        cpu0 = {p.name: cpu_seconds(p.proc.pid) for p in procs}
        count0 = {a.name: a.state_count for a in axes.values()}
        samples0 = {}
        t0 = time.monotonic()
        for a in axes.values():
            a.measuring = True
        drivers = [threading.Thread(target=a.drive, args=(stop,), daemon=True)
                   for a in axes.values()]
        for d in drivers:
            d.start()
        time.sleep(args.seconds)
        elapsed = time.monotonic() - t0
        cpu1 = {p.name: cpu_seconds(p.proc.pid) for p in procs}
        counts = {a.name: a.state_count - count0[a.name] for a in axes.values()}
        for a in axes.values():
            a.measuring = False
        stop.set()
        time.sleep(1.5)    # one more diagnostics message
        print(f'two axis nodes, {elapsed:.1f} s, {os.cpu_count()} CPUs, load average '
              f'{os.getloadavg()[0]:.2f}')
        for p in procs:
            a = axes[p.name]
            d = a.diag
            print(f'--- axis {a.name}')
            print(f'  control rate     {float(d.get("achieved_rate_hz", "nan")):9.1f} Hz '
                  f'(nominal {float(d.get("nominal_rate_hz", "nan")):.0f} Hz), '
                  f'{d.get("samples", "?")} samples, skipped {d.get("skipped_samples", "?")}')
            print(f'  late batches     {d.get("late_batches", "?")} of {d.get("samples", "?")} '
                  f'samples / 10 since start (late = > 1 ms behind its slot), worst lateness '
                  f'{d.get("worst_lateness_ms", "?")} ms (startup included)')
            w = a.window
            if w and a.diag0:
                late = int(d.get('late_batches', 0)) - int(a.diag0.get('late_batches', 0))
                skipped = int(d.get('skipped_samples', 0)) - int(a.diag0.get('skipped_samples', 0))
                run = int(d.get('samples', 0)) - int(a.diag0.get('samples', 0))
                print(f'  during the run   {run / elapsed:9.1f} samples/s, {late} late batches, '
                      f'{skipped} samples skipped, worst lateness {max(w):.3f} ms')
            print(f'  state rate       {counts[a.name] / elapsed:9.1f} Hz')
            if a.latencies:
                print(f'  move_to latency  median {statistics.median(a.latencies) * 1e3:.1f} ms, '
                      f'max {max(a.latencies) * 1e3:.1f} ms (goal sent -> first motion), '
                      f'n={len(a.latencies)}')
            for dist, times in a.moves.items():
                if times:
                    print(f'  {dist * 1e3:4.0f} mm move     median {statistics.median(times):.3f} s, '
                          f'max {max(times):.3f} s, n={len(times)}')
            if a.failures:
                print(f'  failed moves     {len(a.failures)}: {a.failures[:3]}')
            print(f'  CPU              {100.0 * (cpu1[p.name] - cpu0[p.name]) / elapsed:5.1f} % '
                  f'of one core')
        del samples0
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
        for p in procs:
            p.stop()
    return 0


if __name__ == '__main__':
    sys.exit(main())
