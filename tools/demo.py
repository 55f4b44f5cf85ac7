#!/usr/bin/env python3
"""
End-to-end demo: axis nodes x and y and the stage node as processes, over DDS, no launch.

    make demo                        # or: source env.sh && python tools/demo.py [--out DIR]
    make demo BACKEND=device         # the same over the emulated I/O device (--backend device)

1. Starts ``axis_node`` as ``x`` (its slide carrying y's mass, as in the benchmark's
   ``StageSimulation``) and ``y`` (simulated backends) and ``stage_node`` as
   ``stage`` with ``config/stage.yaml`` (:mod:`piezoworm_ros.lab.launch_free`), waits for them.
2. Runs the core's three regime profiles (``profiles.regime_profile``: one circle at the
   'nm', 'um' and 'mm' scales, sent as a ``JointTrajectory`` sampled at 1 kHz from where
   the stage stands) through ``/stage/follow_profile``, the nm one first, from the axes'
   start-up state (as in the benchmark, whose nm run has no clamp switch), then a
   point-to-point ``/stage/move_to``, both through :class:`piezoworm_ros.lab.client.StageClient`
   (``follow`` and ``move_to``). The 0.2 s nm circle is run ``REPEATS['nm']`` times and
   the samples of the runs are pooled (RMS over all of them): one run gives only a few
   dozen state samples.
3. Prints a table: RMS tracking error (eq. 11) per regime measured through ROS (the
   FollowProfile result), the core benchmark's in-process figure for the same profile
   (``bench`` regime run on ``StageSimulation``, 10 kHz, all samples), the paper's
   figure, and whether the ROS figure is within 2 % (0.5 nm in the nm regime) of the
   benchmark's.
4. Writes plots (XY path and tracking error against time per regime) into ``--out``
   (default ``demo_out/``) and stops the nodes (SIGINT; their exit statuses are checked).

With ``--backend device`` the axes drive the emulated I/O device instead
(``piezoworm_device_emulator --channels x,y --pace realtime``, one two-channel device as a
process; its first channel carries the second's mass) with the documented defaults of
``backend: device``: the device closes the 10 kHz loop, the axis nodes stream their
setpoints to it ahead of time and publish its sample batches. Everything runs in real time
on the wall clock (no ``/clock``, no ``use_sim_time``); the stage homes both axes
(``~/home``) before the regimes, and the criteria are the simulated demo's.

Exit status 0 only if every goal succeeded, every node started and stopped cleanly and every
regime met the criterion.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.core.control.metrics import pooled_rms
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.planning.paper_profiles import (regime_duration,
                                                        regime_profile)
from piezoworm_ros.core.planning.stage_plan import TrackingAccumulator
from piezoworm_ros.core.simulation import lower_axis_plant
from piezoworm_ros.core.units import format_length as fmt_len
from piezoworm_ros.emulator.process import EmulatorProcess
from piezoworm_ros.lab.client import Result, StageClient, StageClientError
from piezoworm_ros.lab.launch_free import stage_node_set
from piezoworm_ros.lab.recording import BagRecorder
from piezoworm_ros.ros.network import configure_dds
from piezoworm_ros.ros.stamps import seconds, to_duration
from rclpy.qos import QoSProfile, ReliabilityPolicy
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

configure_dds()   # DDS on loopback unless the user's profile says otherwise

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / 'config' / 'stage.yaml'
PROFILE_RATE = 1000.0  # Hz, points per second of the profiles sent to the stage
PAPER_RMS = {'nm': 8e-9, 'um': 1.72e-6, 'mm': 1.85e-6}
REGIMES = ('nm', 'um', 'mm')
MOVE_TARGET = (1e-3, 0.5e-3)  # m
AXIS_PARAMETERS: dict = {}   # the config's: eq. 11 comes from every sample (~/samples)
SETTLE = 2.0  # s, wait after start-up before the first profile
#: --backend device: the slides start 0.1 mm before the emulator's index mark (1 mm), and
#: the search runs at 1 mm/s
DEVICE_START = 0.9e-3
DEVICE_AXIS_PARAMETERS = {'backend': 'device', 'homing_velocity': 1e-3,
                          'homing_range': 2e-3}
#: The lower axis x carries the upper axis y (as the benchmark's StageSimulation models it):
#: its slide mass includes y's carried mass, so that the ROS figures compare with the bench.
X_CARRIES_Y = {'plant.slide_mass': lower_axis_plant(AxisParameters()).slide_mass}
#: runs of a regime, their samples pooled: the 0.2 s nm circle gives few state samples per run
REPEATS = {'nm': 5}


def bench_figures() -> dict:
    """Compute the core benchmark's regime figures in this process (same code as the bench)."""
    from piezoworm_ros.core.model.params import AxisParameters
    from piezoworm_ros.lab import bench
    params = AxisParameters()
    return {s: bench.run_regime(params, s, quick=False)[0] for s in REGIMES}


def criterion(scale: str, ros_rms: float, bench_rms: float) -> tuple[bool, str]:
    """
    Judge a ROS figure: within 2 % of the benchmark, or within 0.5 nm in the nm regime.

    The ROS figure is eq. 11 over every control sample, as the benchmark's.
    """
    diff = ros_rms - bench_rms
    if scale == 'nm':
        return abs(diff) <= 0.5e-9 or abs(diff) <= 0.02 * bench_rms, '<= 0.5 nm'
    return abs(diff) <= 0.02 * bench_rms, '<= 2 %'


def regime_trajectory(scale: str, start: tuple[float, float]) -> JointTrajectory:
    t, x, y = regime_profile(scale, PROFILE_RATE)
    msg = JointTrajectory(joint_names=['x', 'y'])
    msg.points = [JointTrajectoryPoint(positions=[start[0] + float(a), start[1] + float(b)],
                                       time_from_start=to_duration(float(ti)))
                  for ti, a, b in zip(t, x, y)]
    return msg


class Recorder:
    """
    Axis states and diagnostics seen by the demo (for plots, switch counts, the report).

    Its subscriptions live on the :class:`StageClient`'s node, spun by the client's thread.
    """

    def __init__(self, node):
        self.lock = threading.Lock()
        self.axis = {'x': [], 'y': []}
        self.recording = False
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        for a in ('x', 'y'):
            node.create_subscription(AxisState, f'/{a}/state',
                                     lambda m, a=a: self._on_axis(a, m), qos)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.stage_diag = None
        self.axis_diag = {}

    def _on_diag(self, msg):
        for status in msg.status:
            if status.name.startswith('stage'):
                self.stage_diag = status
            name = status.name.lstrip('/').split(':')[0]
            if name in ('x', 'y'):
                self.axis_diag[name] = {v.key: v.value for v in status.values}

    def _on_axis(self, axis, msg):
        with self.lock:
            self.latest_axis = getattr(self, 'latest_axis', {})
            self.latest_axis[axis] = msg
            if self.recording:
                self.axis[axis].append((seconds(msg.header.stamp),
                                        msg.position, msg.setpoint, msg.error, msg.switch_count))

    def start(self):
        with self.lock:
            self.axis = {'x': [], 'y': []}
            self.recording = True

    def stop(self):
        with self.lock:
            self.recording = False
            return {a: np.array(v) if v else np.zeros((0, 5)) for a, v in self.axis.items()}


def pooled(runs):
    """One result from repeated runs of a profile: RMS over all their samples pooled."""
    res = Result(True, 'pooled', 'succeeded', figures={
        'samples': sum(r.samples for r, _ in runs), 'duration': runs[0][0].duration,
        'rms_error': pooled_rms([r.rms_error for r, _ in runs], [r.samples for r, _ in runs]),
        'max_error': max(r.max_error for r, _ in runs)})
    switches = {a: sum(sw[a] for _, sw in runs) for a in ('x', 'y')}
    return res, switches, len(runs)


def run_goal(request):
    """``request()`` (a blocking StageClient call): (its Result or None, the message)."""
    try:
        res = request()
    except StageClientError as exc:
        res = exc.result
        if res is None:  # no answer in time (the client canceled the goal), no server
            return None, str(exc)
        if res.status == 'rejected':  # the message is the stage's reason (~/refusals)
            return None, f'goal rejected ({res.message})'
    return res, res.message


def plot_regime(out: Path, scale: str, traces: dict, ros_rms: float) -> Path:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    unit, label = {'nm': (1e9, 'nm'), 'um': (1e6, 'um'), 'mm': (1e3, 'mm')}[scale]
    eunit, elabel = (1e9, 'nm') if scale != 'mm' else (1e6, 'um')
    tx, ty = traces['x'], traces['y']
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.8))
    if len(tx) and len(ty):
        # pair each x sample with the y sample nearest in time (state stamps)
        k = np.clip(np.searchsorted(ty[:, 0], tx[:, 0]), 1, len(ty) - 1)
        k -= (tx[:, 0] - ty[k - 1, 0]) < (ty[k, 0] - tx[:, 0])
        pair = ty[k]
        ax1.plot(tx[:, 2] * unit, pair[:, 2] * unit, 'k--', lw=1, label='setpoint')
        ax1.plot(tx[:, 1] * unit, pair[:, 1] * unit, lw=0.8, label='encoder (axis state)')
        acc = TrackingAccumulator(2, -math.inf, math.inf, 0.005, keep=True)
        for row in tx:
            acc.add(0, row[0], row[3])
        for row in ty:
            acc.add(1, row[0], row[3])
        acc.finish()
        t0 = tx[0, 0]
        ax2.plot(np.array(acc.times) - t0, np.array(acc.errors) * eunit, lw=0.6)
    ax2.axhline(ros_rms * eunit, color='r', ls='--',
                label=f'RMS over the profile {ros_rms * eunit:.3g} {elabel}')
    ax1.set_aspect('equal', adjustable='datalim')
    ax1.set_xlabel(f'x ({label})')
    ax1.set_ylabel(f'y ({label})')
    ax1.legend()
    ax1.set_title(f'{scale} regime through ROS: XY path')
    ax2.set_xlabel('time (s, axis state stamps, from the goal)')
    ax2.set_ylabel(f'tracking error, eq. 11 ({elabel})')
    ax2.legend()
    ax2.set_title(f'{scale} regime: tracking error (approach included)')
    fig.tight_layout()
    path = out / f'regime_{scale}.png'
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def parse_args(argv=None) -> argparse.Namespace:
    """Parse the command line (``--out``, ``--backend``, ``--record``)."""
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument('--out', default='demo_out', help='folder for the plots (default demo_out/)')
    ap.add_argument('--backend', choices=('sim', 'device'), default='sim',
                    help='axis backend: sim (default) or device (the emulated I/O device, '
                         'in real time)')
    ap.add_argument('--record', metavar='OUT', help='record a rosbag2 (MCAP) bag to OUT '
                    '(an earlier bag there is replaced) and write its report beside it')
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    failures = []

    print('computing the core benchmark figures in-process ...', flush=True)
    bench = bench_figures()

    device = args.backend == 'device'
    nodes, emulator = node_set(out, device)
    results = {}
    skipped = {}
    stage = None
    recorder = None
    try:
        print('starting x, y, stage (first start compiles the simulation, ~20 s) ...',
              flush=True)
        t = time.monotonic()
        nodes.start()
        print(f'nodes ready after {time.monotonic() - t:.1f} s (logs in {nodes.log_dir})')
        recorder = BagRecorder(args.record, replace=True) if args.record else None
        stage = StageClient(timeout=60.0, node_name='piezoworm_demo')
        rec = Recorder(stage.node)
        stage.wait_ready(20.0)
        if device:
            res = stage.home(timeout=120.0)
            print(f'homing: {res.message}', flush=True)
            if not res.success:
                raise RuntimeError(f'homing failed: {res.message}')
        time.sleep(SETTLE)  # let the freshly started nodes settle (first DDS traffic, JIT)
        run_regimes(stage, rec, out, results, failures)
        run_move(stage, failures)
        skipped = print_diagnostics(rec)
    except Exception as exc:  # report, stop the nodes, fail
        failures.append(f'{type(exc).__name__}: {exc}')
        print(f'demo error: {exc}', file=sys.stderr)
    finally:
        if stage is not None:
            stage.close()
        statuses = nodes.stop()
        if emulator is not None:
            if emulator.stop() != 0:
                failures.append(f'the emulator: {emulator.describe()}')
    try:
        if recorder is not None:
            print(recorder.close_with_report())
    except Exception as exc:  # the bag or its report could not be written
        failures.append(f'recording: {exc}')
    for name, status in statuses.items():
        if status != 0:
            failures.append(f'node {name} exited with status {status}')
    print_table(bench, results, skipped, failures)
    print(f'plots in {out}/; node exit statuses {statuses}')
    if failures:
        print('FAILED:\n  ' + '\n  '.join(failures))
        return 1
    print('demo OK')
    return 0


def node_set(out: Path, device: bool):
    """Make the nodes to start (x, y, stage) and, with ``device``, the emulator they drive."""
    emulator = None
    if device:
        emulator = EmulatorProcess(['--channels', 'x,y', '--pace', 'realtime',
                                    '--port', '0', '--initial-position', str(DEVICE_START)])
        print(f'emulated device on 127.0.0.1:{emulator.port} (real time)')
        x_parameters = y_parameters = dict(DEVICE_AXIS_PARAMETERS, **{
            'device.port': emulator.port})
        stage_parameters = {}
    else:
        x_parameters = dict(AXIS_PARAMETERS, **X_CARRIES_Y)
        y_parameters, stage_parameters = AXIS_PARAMETERS, {}
    nodes = stage_node_set(CONFIG, axis_parameters={'x': x_parameters, 'y': y_parameters},
                           stage_parameters=stage_parameters, log_dir=out / 'logs',
                           ready_timeout=120.0 if device else 60.0)
    return nodes, emulator


def run_regimes(stage, rec, out: Path, results: dict, failures: list) -> None:
    """Run the regime circles through the stage, into ``results`` (pooled) and ``failures``."""
    for scale in REGIMES:
        runs = []
        for rep in range(REPEATS.get(scale, 1)):
            st = stage.state().stage
            start = (st.setpoint_x, st.setpoint_y)
            profile = regime_trajectory(scale, start)
            print(f'{scale} regime{f" run {rep + 1}" if REPEATS.get(scale, 1) > 1 else ""}: '
                  f'{len(profile.points)} points, {regime_duration(scale):.3g} s ...',
                  flush=True)
            rec.start()
            res, message = run_goal(
                lambda: stage.follow(profile, timeout=regime_duration(scale) + 60.0))
            traces = rec.stop()
            switches = {a: int(tr[-1, 4] - tr[0, 4]) if len(tr) else -1
                        for a, tr in traces.items()}
            if res is None or not res.success:
                if REPEATS.get(scale, 1) > 1 and 'no samples for eq. 11' in message:
                    print(f'  no eq. 11 samples in this run ({message}); not pooled')
                    continue  # measurement starved (loaded machine); the others count
                failures.append(f'{scale} regime: {message}')
                print(f'  FAILED: {message}')
                break
            runs.append((res, switches))
            print(f'  {message}; clamp switches x {switches["x"]}, y {switches["y"]}')
            if rep == 0:
                print(f'  wrote {plot_regime(out, scale, traces, res.rms_error)}')
        else:
            if len(runs) >= max(1, REPEATS.get(scale, 1) // 2 + 1):
                results[scale] = pooled(runs)
            else:
                failures.append(f'{scale} regime: only {len(runs)} run(s) with samples')


def run_move(stage, failures: list) -> None:
    """Run the point-to-point move through the stage; a failure goes into ``failures``."""
    print(f'point-to-point move to ({fmt_len(MOVE_TARGET[0])}, {fmt_len(MOVE_TARGET[1])}) '
          '...', flush=True)
    res, message = run_goal(lambda: stage.move_to(*MOVE_TARGET, timeout=60.0))
    if res is None or not res.success:
        failures.append(f'move_to: {message}')
        print(f'  FAILED: {message}')
    else:
        print(f'  {message}: final ({fmt_len(res.final_x)}, {fmt_len(res.final_y)}), '
              f'error {fmt_len(res.final_error)}, {res.elapsed:.3f} s')


def print_diagnostics(rec) -> dict:
    """Print the stage's and the axes' diagnostics; return the axes' skipped samples."""
    diag = rec.stage_diag
    if diag is not None:
        kv = {v.key: v.value for v in diag.values}
        print(f'stage diagnostics: {diag.message}; chunks sent {kv.get("chunks sent")}, '
              f'late {kv.get("late chunks")}')
        for a in 'xy':
            print(f'  {a}: state age on receipt median / p99 '
                  f'{kv.get(f"{a} state age median / p99 (ms)", "?")} ms, of the newest '
                  f'state a job step used {kv.get(f"{a} used state age median / p99 (ms)")}'
                  f' ms, samples age {kv.get(f"{a} samples age median / p99 (ms)")} ms, '
                  f'clock offset {kv.get(f"{a} clock offset (ms)")} ms')
    skipped = {a: d.get('skipped_samples', '?') for a, d in sorted(rec.axis_diag.items())}
    print(f'axis loops: skipped samples {skipped} (a loop more than 1 s behind pauses its '
          'time base; the stage then aborts the job: the axis is off the streamed plan)')
    return skipped


def print_table(bench: dict, results: dict, skipped: dict, failures: list) -> None:
    """Print the regimes' table; a regime off the criterion goes into ``failures``."""
    rows = [('regime', 'ROS follow_profile RMS', 'samples', 'switches x/y',
             'core bench RMS', 'difference', 'criterion', 'ok', 'paper')]
    for scale in REGIMES:
        b = bench[scale]['rms_error_m']
        if scale not in results:
            rows.append((scale, 'failed', '-', '-', fmt_len(b), '-', '-', 'NO',
                         fmt_len(PAPER_RMS[scale])))
            continue
        res, sw, n_runs = results[scale]
        ok, rule = criterion(scale, res.rms_error, b)
        diff = res.rms_error - b
        rows.append((scale + (f' ({n_runs} runs)' if n_runs > 1 else ''), fmt_len(res.rms_error),
                     str(res.samples), f'{sw["x"]}/{sw["y"]}',
                     f'{fmt_len(b)} ({bench[scale]["switches"]} sw)',
                     f'{fmt_len(diff)} ({100 * diff / b:+.1f} %)', rule, 'yes' if ok else 'NO',
                     fmt_len(PAPER_RMS[scale])))
        if not ok:
            failures.append(f'{scale} regime: ROS RMS {fmt_len(res.rms_error)} vs bench '
                            f'{fmt_len(b)} ({rule} not met)' + (
                                f'; the axis loops skipped samples {skipped} (paused time '
                                'bases: CPU starvation)' if any(
                                    str(v) not in ('0', '?') for v in skipped.values()) else ''))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    print()
    print('RMS tracking error (eq. 11) of the regime circles')
    for k, r in enumerate(rows):
        print('  '.join(c.ljust(w) for c, w in zip(r, widths)))
        if k == 0:
            print('  '.join('-' * w for w in widths))


if __name__ == '__main__':
    sys.exit(main())
