#!/usr/bin/env python3
"""
Benchmark (not a test): the axis loops while the stage streams the mm-regime circle.

    source env.sh && python tools/bench_axis_nodes.py [--seconds 60]    (or: make bench-axis,
    make bench-axis BENCH_ARGS='--seconds 600' for the target run)
    python tools/bench_axis_nodes.py --backend device [--pace realtime]   (make bench-device)

Starts the installed ``axis_node`` as ``x`` and ``y`` and ``stage_node`` as ``stage`` with
``config/stage.yaml`` (:mod:`piezoworm_ros.lab.launch_free`), then for ``--seconds`` sends the
mm-regime circle (``profiles.regime_profile('mm')``, 20 s, 2 mm across) to
``/stage/follow_profile`` again and again, and reports over that window:

* per axis and in total: achieved control rate (samples run per second, from the loop's own
  count in ``/diagnostics``), late batches (a batch more than 1 ms behind its slot) and the
  worst lateness, skipped samples;
* the age of ``~/state`` and of ``~/samples`` at a separate subscriber (a process of its own
  that takes the messages raw, ``--ages``: receipt time on its ROS clock minus the stamp of
  the newest sample): median and p99;
* CPU of every process (the axis nodes, their loop processes, the stage node) and of the
  three nodes together, as % of one core (utime + stime from ``/proc/<pid>/stat``);
* what the loop processes were granted (scheduling, CPU affinity), and the profiles run;
* with the loops on the host (``--backend sim``), the platform's floor under the late batches
  over the same window: how often a compiled ``SCHED_FIFO`` thread that only sleeps to the
  batch period's boundaries wakes more than 1 ms late (``tools/bench_wake_floor.py``),
  and, after the windows with the nodes stopped, one simulated axis' realtime factor as
  ``piezoworm_bench`` measures it (the ideal model, the 1 Hz sine; wall clock and own CPU
  time);
* a one-line verdict against the targets (docs/benchmarks.md).

``--backend device`` runs the axes on the emulated I/O device instead (one two-channel
``piezoworm_device_emulator`` as a process) and homes them through the stage first. In
``--pace realtime`` (the default, as deployed) the axis nodes have the documented defaults of
``backend: device``: the device closes the loop and the nodes stream setpoints ahead; the
bench adds per axis the stream's figures from ``/diagnostics`` (batches, lost batches and
ticks, blocks, resent and missed blocks, the device's underruns and late blocks, the lowest
buffer level, the clock model's drift), and the emulator's events in the window (underruns,
link holds, safe states, clock slips, overruns), its lateness and its CPU. ``--pace
lockstep`` runs the per-tick mode (``device.control: host``) on the emulator's ``/clock``
with ``--watchdog`` as ``device.watchdog_timeout``.

DDS stays on this machine (piezoworm_ros.ros.network, docs/network.md). Figures on a machine
shared with other work are pessimistic: the load average is printed with them.
"""
import argparse
import json
import os
from pathlib import Path
import struct
import subprocess
import sys
import threading
import time

sys.path.insert(0, str(Path(__file__).resolve().parent))

from demo import (CONFIG, DEVICE_AXIS_PARAMETERS, DEVICE_START,  # noqa: E402
                  regime_trajectory, run_goal)
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
import numpy as np  # noqa: E402
from piezoworm_interfaces.msg import AxisSamples, AxisState, StageState  # noqa: E402
from piezoworm_ros.core.planning.paper_profiles import regime_duration  # noqa: E402
from piezoworm_ros.emulator.process import EmulatorProcess  # noqa: E402
from piezoworm_ros.lab.client import StageClient, StageClientError  # noqa: E402
from piezoworm_ros.lab.launch_free import child_pids, stage_node_set  # noqa: E402
from piezoworm_ros.ros.context import ros_context, RosOwner  # noqa: E402
from piezoworm_ros.ros.network import configure_dds  # noqa: E402
import rclpy  # noqa: E402
import yaml  # noqa: E402

configure_dds()   # DDS on loopback unless the user's profile says otherwise

AXES = ('x', 'y')
TICKS = os.sysconf('SC_CLK_TCK')


def cpu_seconds(pid):
    """Return utime + stime of a process (s), or None once it is gone."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
    except FileNotFoundError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICKS


#: a message's header stamp (sec, nanosec), little endian, after its 4-byte CDR header
HEADER_STAMP = struct.Struct('<iI')


def measure_ages(seconds: float) -> int:
    """``--ages SECONDS``: subscribe for that long, print the ages (s) as JSON."""
    ages = {f'{a} {kind}': [] for a in AXES for kind in ('state', 'samples')}
    with ros_context() as ros:   # the node, its executor and the context destroyed in order
        node = ros.create_node('bench_axis_ages')

        def keep(key):
            def cb(data):
                now = node.get_clock().now().nanoseconds
                sec, nanosec = HEADER_STAMP.unpack_from(data, 4)   # after the CDR header
                ages[key].append((now - sec * 10**9 - nanosec) * 1e-9)
            return cb
        # raw, the stamps read from the bytes: the subscriber's own load is kept small
        for a in AXES:
            node.create_subscription(AxisState, f'/{a}/state', keep(f'{a} state'), 100,
                                     raw=True)
            node.create_subscription(AxisSamples, f'/{a}/samples', keep(f'{a} samples'), 100,
                                     raw=True)
        executor = ros.executor(node)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        print(json.dumps(ages), flush=True)
    return 0


class Watch:
    """What the bench sees of the axes and the stage (diagnostics, stage state)."""

    def __init__(self, node):
        self.lock = threading.Lock()
        self.diag = {a: [] for a in AXES}   # (receipt time, values)
        self.stage = None
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 50)
        node.create_subscription(StageState, '/stage/state', self._on_stage, 10)

    def _on_diag(self, msg):
        now = time.monotonic()
        for st in msg.status:
            if st.hardware_id in AXES:
                values = {kv.key: kv.value for kv in st.values}
                with self.lock:
                    self.diag[st.hardware_id].append((now, values))

    def window(self, axis, t0, t1):
        """Return the diagnostics received in [t0, t1 + 1.1 s] (each covers the second before)."""
        with self.lock:
            return [(t, v) for t, v in self.diag[axis] if t0 <= t <= t1 + 1.1]

    def _on_stage(self, msg):
        self.stage = msg

    def diag_of(self, axis):
        with self.lock:
            return dict(self.diag[axis][-1][1]) if self.diag[axis] else {}


def drive(stage, stop, outcomes):
    """Drive the mm circle through ``StageClient.follow``, again and again, until ``stop``."""
    while not stop.is_set():
        st = stage.state().stage
        profile = regime_trajectory('mm', (st.setpoint_x, st.setpoint_y))
        res, message = run_goal(
            lambda: stage.follow(profile, timeout=regime_duration('mm') + 60.0))
        outcomes.append((res is not None and res.success, message))


def pct(values, q):
    return float(np.percentile(np.asarray(values), q)) if values else float('nan')


def main():
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--seconds', type=float, default=60.0,
                    help='measured window, s (600 for the target run)')
    ap.add_argument('--backend', choices=('sim', 'device'), default='sim',
                    help='axis backend (device: the emulated I/O device)')
    ap.add_argument('--pace', choices=('realtime', 'lockstep'), default='realtime',
                    help="--backend device: the emulator's pacing (lockstep: on its /clock)")
    ap.add_argument('--watchdog', type=float, default=0.02,
                    help='--backend device: device.watchdog_timeout, s')
    ap.add_argument('--batch-period', type=float, default=None,
                    help="the axes' batch_period, s (default: config/stage.yaml's)")
    ap.add_argument('--rest-seconds', type=float, default=10.0,
                    help='window at rest (holding, nothing streamed) before the circles, s')
    ap.add_argument('--ages', type=float, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.ages is not None:
        return measure_ages(args.ages)
    device = args.backend == 'device'
    nodes, emulator = node_set(args, device)
    ros = RosOwner(rclpy.get_default_context())
    stage = None
    try:
        node = ros.create_node('bench_axis_nodes')
        watch = Watch(node)
        # the events executor: a Python one took up to half a core for the stage's ~/state
        # alone, beside the processes measured
        ros.spin(node)
        print('starting x, y, stage ...', flush=True)
        nodes.start()
        # the driver reads the stage's state only: it is no third reader of the axes' states
        stage = StageClient(timeout=60.0, node_name='bench_axis_driver', axis_states=False)
        try:
            stage.wait_ready(20.0)
        except StageClientError as exc:
            if not device:
                raise
            print(f'the stage is not ready: {exc}', flush=True)
        if device:
            try:
                res = stage.home(timeout=120.0)
                print(f'homing: {res.message}', flush=True)
            except StageClientError as exc:
                print(f'homing: {exc}', flush=True)
        while watch.stage is None or any(not watch.diag_of(a) for a in AXES):
            time.sleep(0.05)
        time.sleep(2.0)
        procs = {f'{a} node': nodes[a].proc.pid for a in AXES}
        for a in AXES:
            for pid in child_pids(nodes[a].proc.pid):
                procs[f'{a} loop'] = pid
        procs['stage node'] = nodes['stage'].proc.pid
        if emulator is not None:
            procs['emulator'] = emulator.proc.pid
        rest = measure_rest(args, procs)
        window = measure(args, stage, procs, emulator)
        factor = None
        if not device:
            # as piezoworm_bench measures it: after the windows, with the nodes stopped (and
            # numba imported only now, outside the driver's measured CPU)
            from piezoworm_ros.lab.bench import realtime_factors
            nodes.stop()
            factor = realtime_factors()
        report(args, watch, procs, emulator, window, rest, factor)
    finally:
        if stage is not None:
            stage.close()
        ros.close()   # the node, its executor and the context, in order
        nodes.stop()
        if emulator is not None:
            emulator.stop()
    return 0


def node_set(args, device):
    """Make the axis and stage nodes to start and, with ``device``, the emulator they drive."""
    emulator = None
    parameters, stage_parameters = {}, {}
    if device:
        lockstep = args.pace == 'lockstep'
        emulator = EmulatorProcess(['--channels', ','.join(AXES), '--pace', args.pace,
                                    '--initial-position', str(DEVICE_START)]
                                   + (['--clock'] if lockstep else []))
        parameters = dict(DEVICE_AXIS_PARAMETERS, **{'device.port': emulator.port})
        if lockstep:   # on the emulator's /clock: the per-tick mode
            parameters.update({'device.control': 'host', 'use_sim_time': True,
                               'device.watchdog_timeout': args.watchdog})
            stage_parameters = {'use_sim_time': True}
    if args.batch_period is not None:
        parameters = dict(parameters, batch_period=args.batch_period)
    # over a realtime device the axes may be in fault from the start (a Python host may not
    # hold the 10 kHz exchange): then the figures say so, the bench does not wait
    nodes = stage_node_set(CONFIG, axes=AXES, axis_parameters={a: parameters for a in AXES},
                           stage_parameters=stage_parameters, wait_for_holding=not device,
                           ready_timeout=120.0)
    return nodes, emulator


def cpu_percent(procs, seconds):
    """Each process' CPU over the next ``seconds``, % of one core (None: it is gone)."""
    cpu0 = {name: cpu_seconds(pid) for name, pid in procs.items()}
    t0 = time.monotonic()
    time.sleep(seconds)
    elapsed = time.monotonic() - t0
    cpu1 = {name: cpu_seconds(pid) for name, pid in procs.items()}
    return {name: (None if cpu0[name] is None or cpu1[name] is None
                   else 100.0 * (cpu1[name] - cpu0[name]) / elapsed) for name in procs}


def measure_rest(args, procs):
    """Measure the nodes' CPU while the stage holds and nothing is streamed."""
    if args.rest_seconds <= 0:
        return {}
    print(f'at rest for {args.rest_seconds:g} s ...', flush=True)
    return cpu_percent(procs, args.rest_seconds)


def measure(args, stage, procs, emulator):
    """Drive the circles for ``--seconds``; the window's times, CPU, ages and outcomes."""
    events0 = len(emulator.events) if emulator is not None else 0
    stop, outcomes = threading.Event(), []
    driver = threading.Thread(target=drive, args=(stage, stop, outcomes),
                              daemon=True)
    driver.start()
    time.sleep(1.0)                      # the first profile is under way
    ages_proc = subprocess.Popen([sys.executable, __file__, '--ages', str(args.seconds)],
                                 stdout=subprocess.PIPE, text=True)
    floor_proc = None
    if args.backend == 'sim':   # a loop on the host: what a compiled one would do beside it
        floor_proc = subprocess.Popen(
            [sys.executable, os.path.join(os.path.dirname(__file__), 'bench_wake_floor.py'),
             '--seconds', str(args.seconds), '--period', str(args.batch_period or
                                                             config_batch_period())],
            stdout=subprocess.PIPE, text=True)
    # the bench's own processes load the machine too: measured, not counted as the nodes'
    procs['bench driver'], procs['age subscriber'] = os.getpid(), ages_proc.pid
    cpu0 = {name: cpu_seconds(pid) for name, pid in procs.items()}
    t0 = time.monotonic()
    time.sleep(args.seconds)
    t1 = time.monotonic()
    elapsed = t1 - t0
    cpu1 = {name: cpu_seconds(pid) for name, pid in procs.items()}
    time.sleep(1.2)                      # one more diagnostics message
    stop.set()
    ages = json.loads(ages_proc.communicate(timeout=60.0)[0].strip().splitlines()[-1])
    floor = floor_proc.communicate(timeout=60.0)[0].strip() if floor_proc else ''
    return {'t0': t0, 't1': t1, 'elapsed': elapsed, 'cpu0': cpu0, 'cpu1': cpu1,
            # the profiles that ended in the window: the one under way is cut off by the end
            'ages': ages, 'outcomes': list(outcomes), 'events0': events0, 'floor': floor}


def config_batch_period() -> float:
    """Return the axes' batch_period in config/stage.yaml (x's), s."""
    with open(CONFIG) as f:
        return float(yaml.safe_load(f)['x']['ros__parameters']['batch_period'])


def report(args, watch, procs, emulator, window, rest, factor=None):
    """Print the figures of the measured windows, per axis and in total, and the verdict."""
    device = emulator is not None
    t0, t1, elapsed = window['t0'], window['t1'], window['elapsed']
    cpu0, cpu1, ages, outcomes = (window['cpu0'], window['cpu1'], window['ages'],
                                  window['outcomes'])
    print(f'two axes and the stage streaming the mm circle, {elapsed:.1f} s, '
          f'{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} (1 min)')
    total_samples = total_late = total_skipped = 0
    worst = 0.0
    total_rate = 0.0
    for a in AXES:
        diags = watch.window(a, t0, t1)
        (ta, d0), (tb, d1) = diags[0], diags[-1]
        run = int(d1['samples']) - int(d0['samples'])
        rate = run / (tb - ta)           # between two diagnostics of the loop
        late = int(d1['late_batches']) - int(d0['late_batches'])
        skipped = int(d1['skipped_samples']) - int(d0['skipped_samples'])
        worst_a = max(float(v['worst_lateness_last_s_ms']) for _, v in diags[1:])
        total_samples, total_late, total_skipped = (total_samples + run,
                                                    total_late + late,
                                                    total_skipped + skipped)
        total_rate += rate
        worst = max(worst, worst_a)
        print(f'--- axis {a}: loop process {procs.get(f"{a} loop", "?")}, '
              f'{d1.get("loop_scheduling", "?")}, CPUs {d1.get("loop_cpu_affinity", "?")}')
        print(f'  control rate      {rate:9.1f} samples/s (nominal '
              f'{float(d1["nominal_rate_hz"]):.0f}; {run} samples in {tb - ta:.1f} s), '
              f'skipped {skipped}')
        print(f'  late batches      {late} (> 1 ms), worst lateness {worst_a:.3f} ms')
        for kind in ('state', 'samples'):
            seen = ages[f'{a} {kind}']
            print(f'  ~/{kind:<8} age   median {pct(seen, 50) * 1e3:6.2f} ms, p99 '
                  f'{pct(seen, 99) * 1e3:6.2f} ms, n={len(seen)}')
        if device and args.pace == 'lockstep':
            print_link_figures(d0, d1)
        elif device:
            print_stream_figures(d0, d1, emulator.report(a))
    print('--- total')
    print(f'  control rate      {total_rate:9.1f} samples/s (two axes), '
          f'skipped {total_skipped}')
    print(f'  late batches      {total_late} (> 1 ms), worst lateness {worst:.3f} ms')
    if window['floor']:
        print(f'  platform floor    a compiled sleeper beside: {window["floor"]}')
    cpu = {}
    for name in procs:
        if cpu0[name] is not None and cpu1[name] is not None:
            cpu[name] = 100.0 * (cpu1[name] - cpu0[name]) / elapsed
    print('  CPU (% of one core) ' + ', '.join(f'{n} {v:.1f}' for n, v in cpu.items()))
    nodes_cpu = sum(v for n, v in cpu.items()
                    if n not in ('emulator', 'bench driver', 'age subscriber'))
    print(f'  CPU of the nodes (and their loop processes) together {nodes_cpu:.1f} % of one core')
    if emulator is not None:
        events = emulator.events[window['events0']:]
        kinds = ('watchdog_trip', 'underrun', 'link_hold', 'safe_state', 'clock_slip',
                 'overrun', 'block_refused')
        counted = {k: sum(1 for e in events if e['event'] == k) for k in kinds}
        print(f'  emulator          pace {args.pace}; events in the window: '
              + ', '.join(f'{k} {n}' for k, n in counted.items()))
        for e in events:
            if e['event'] in kinds[:4]:
                print(f'    {e}')
    ok = sum(1 for s, _ in outcomes if s)
    print(f'  profiles          {len(outcomes)} ended, {ok} succeeded' +
          (f'; failures: {[m for s, m in outcomes if not s]}' if ok < len(outcomes)
           else ''))
    at_rest = {}
    if rest:
        print(f'--- at rest ({args.rest_seconds:g} s, holding, nothing streamed)')
        print('  CPU (% of one core) ' + ', '.join(f'{n} {v:.1f}' for n, v in rest.items()
                                                   if v is not None))
        at_rest = {'stage': rest.get('stage node') or 0.0}
        at_rest.update({a: (rest.get(f'{a} node') or 0.0) + (rest.get(f'{a} loop') or 0.0)
                        for a in AXES})
    if factor is not None:
        print('--- the core simulation (one axis, ideal model, the 1 Hz sine; the nodes '
              'stopped)')
        print(f'  realtime factor   {factor[0]:.1f} x wall clock, {factor[1]:.1f} x own CPU time '
              '(medians)')
    print_verdict(device, nodes_cpu, total_late, ages, ok == len(outcomes) > 0, at_rest,
                  factor)


def print_verdict(device, nodes_cpu, late, ages, all_succeeded, at_rest, factor=None):
    """One line: the figures against the targets of the backend's bench (docs/benchmarks.md)."""
    checks = []
    state_ages = [ages[f'{a} state'] for a in AXES]
    median = max(pct(seen, 50) for seen in state_ages) * 1e3
    p99 = max(pct(seen, 99) for seen in state_ages) * 1e3
    checks.append((f'CPU streaming {nodes_cpu:.1f} % <= {40 if device else 60} %',
                   nodes_cpu <= (40.0 if device else 60.0)))
    checks.append((f'~/state age median {median:.2f} ms <= 5 ms', median <= 5.0))
    checks.append((f'p99 {p99:.2f} ms <= 20 ms', p99 <= 20.0))
    checks.append(('every profile succeeded', all_succeeded))
    if not device:
        checks.append((f'{late} late batches == 0', late == 0))
        if at_rest:
            checks.append((f'stage at rest {at_rest["stage"]:.1f} % <= 5 %',
                           at_rest['stage'] <= 5.0))
            checks.extend((f'{a} at rest (node + loop) {at_rest[a]:.1f} % <= 12 %',
                           at_rest[a] <= 12.0) for a in AXES)
        if factor is not None:
            checks.append((f'realtime factor {factor[0]:.1f} x >= 100 x', factor[0] >= 100.0))
    missed = [text for text, met in checks if not met]
    print('verdict: ' + ('every target met' if not missed else 'missed: ' + '; '.join(missed))
          + ' (' + '; '.join(text for text, met in checks if met) + ')')


def print_stream_figures(d0, d1, device_report):
    """Print the stream's counters over the window (diagnostics) and the channel's report."""
    def count(key):
        try:
            return int(d1.get(f'stream {key}', 0)) - int(d0.get(f'stream {key}', 0))
        except ValueError:
            return 0
    print(f'  stream            {count("batches")} batches, lost {count("lost batches")} '
          f'({count("lost ticks")} ticks); blocks {count("blocks")}, resent '
          f'{count("resent blocks")}, missed {count("missed blocks")}, replaced from '
          f'{count("replaced from")}; device underruns {count("device underruns")}, late '
          f'blocks {count("device late blocks")}')
    print(f'  stream            lowest buffer {d1.get("stream buffer min ms", "?")} ms, '
          f'clock drift {d1.get("stream clock drift ppm", "?")} ppm, restarts '
          f'{d1.get("stream clock restarts", "?")}; emulator channel: '
          f'max lateness {device_report.get("max_lateness_ms")} ms, clock slip '
          f'{device_report.get("clock_slip_ms")} ms (since start), state '
          f'{device_report.get("stream_state")}')


def print_link_figures(d0, d1):
    """Print the device link's counters over the window, per million ticks, and its round trip."""
    def count(key):
        try:
            return int(d1.get(key, 0)) - int(d0.get(key, 0))
        except ValueError:
            return 0
    ticks = max(1, count('link samples') + count('link missed ticks'))
    per_m = 1e6 / ticks
    late = count('link late commands') * per_m
    uncommanded = (count('link missed ticks') + count('link stale samples')) * per_m
    print(f'  link              {ticks} ticks; late commands {late:.0f}/M, ticks without a '
          f'command {uncommanded:.0f}/M; '
          f'round trip median {d1.get("round trip median (us)", "?")} us, p99 '
          f'{d1.get("round trip p99 (us)", "?")} us, max {d1.get("round trip max (us)", "?")} us')


if __name__ == '__main__':
    sys.exit(main())
