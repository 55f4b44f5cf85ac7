#!/usr/bin/env python3
"""
Benchmark (not a test): two axes over the emulated I/O device, and the fault figures.

    source env.sh && python tools/bench_device_link.py [--seconds 60] [--pace realtime]
    source env.sh && python tools/bench_device_link.py --faults        (or: make bench-device)
    source env.sh && python tools/bench_device_link.py --streaming [--seconds 30]

Default run: starts ``piezoworm_device_emulator --channels x,y`` and one host process per
axis, each running the axis loop (``AxisLoop``) on ``DeviceBackend`` in a process of its
own, without ROS; both axes track the mm-regime circle (``profiles.regime_profile('mm')``,
2 mm in 20 s) repeated for ``--seconds``. It prints per axis: ticks, late commands (device
count) and ticks without a command per million ticks, stale samples, round trip (COMMAND
sent to the SAMPLE acknowledging it) median/p99/max, the loop's achieved rate, faults (each
is reset and the run goes on), and the CPU of each process. A fault of an axis is reset
and the circle restarted, so that the counts stay comparable.

``--faults`` runs the fault scenarios and prints one figure each: host killed with SIGKILL
while moving (watchdog trip after the last command, slide drift in the second after),
device killed (time to the axis fault, then ``reset_fault`` after a restart: unhomed),
5 % drop + 1 % corruption (counters, tracking), a 50 ms stall (fault, clamp 0 V), a
different layout hash (the refusal). Everything binds to 127.0.0.1.

``--streaming`` (protocol version 2): the emulator closes the loop of both channels and a
scripted host in this process streams the mm circle to them ``--lookahead-ms`` ahead; it
prints per axis the batches, lost batches, underruns, blocks not applied, the emulator's
lateness and the stream's bytes and frames per second each way, and the emulator's CPU.
"""
import argparse
import json
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
from piezoworm_ros.core.axis.interface import MODE_FAULT
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.loop import AxisLoop
from piezoworm_ros.core.backends.device import DeviceBackend
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.errors import BackendError, PiezowormError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.planning.paper_profiles import regime_profile
from piezoworm_ros.emulator.process import EmulatorProcess, wait_until

TICKS = os.sysconf('SC_CLK_TCK')
EMULATOR = shutil.which('piezoworm_device_emulator')


def cpu_seconds(pid):
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS   # utime + stime


def circle(axis, seconds, point_rate=1000.0):
    """Build the mm circle for ``axis`` repeated to cover ``seconds`` (times from 0, m)."""
    t, x, y = regime_profile('mm', point_rate)
    one = x if axis == 'x' else y
    laps = max(1, int(math.ceil(seconds / t[-1])))
    times = np.concatenate([t[:-1] + k * t[-1] for k in range(laps)] + [[laps * t[-1]]])
    positions = np.concatenate([one[:-1]] * laps + [[one[-1]]])
    return times, positions


def make_loop(port, axis, watchdog, sample_timeout=0.02, connect_timeout=1.0):
    params = AxisParameters()
    backend = DeviceBackend('127.0.0.1', port, axis, watchdog_timeout=watchdog,
                            connect_timeout=connect_timeout, sample_timeout=sample_timeout)
    return AxisLoop(backend, params, LoopLimits(), name=axis), backend


# ----------------------------------------------------------------------------- host child

def host_main(args):
    """One axis' host process: the loop on the device backend, the circle, figures."""
    loop, backend = make_loop(args.port, args.host_axis, args.watchdog_ms * 1e-3)
    times, positions = circle(args.host_axis, args.seconds)
    loop.start()
    faults, reasons = 0, []
    totals = {}      # the link's counters restart with each session (each reset_fault)

    def bank():
        for key, value in backend.link.counters.as_dict().items():
            totals[key] = totals.get(key, 0) + value
    t_end = time.monotonic() + args.seconds
    start_circle = True
    while time.monotonic() < t_end:
        snap = loop.snapshot()
        if snap.mode == MODE_FAULT:
            faults += 1
            if len(reasons) < 5:
                reasons.append(snap.fault[:160])
            bank()
            try:
                loop.reset_fault()
                start_circle = True
            except (PiezowormError, BackendError):
                time.sleep(0.05)
            continue
        if start_circle:
            try:
                origin = loop.snapshot().setpoint
                loop.send_trajectory(loop.now() + 0.2 + times, origin + positions)
                start_circle = False
            except PiezowormError:
                time.sleep(0.01)
                continue
        time.sleep(0.05)
    stats = loop.stats()
    link = backend.link
    loop.stop()
    bank()
    c = totals
    print(json.dumps({'axis': args.host_axis, 'samples': c['samples'],
                      'commands': c['commands'], 'late_commands': c['late_commands'],
                      'missed_ticks': c['missed_ticks'], 'stale_samples': c['stale_samples'],
                      'sequence_gaps': c['sequence_gaps'], 'crc_errors': c['crc_errors'],
                      'round_trip': link.round_trips.summary(),
                      'achieved_rate': stats.achieved_rate, 'loop_samples': stats.samples,
                      'faults': faults, 'fault_reasons': reasons}), flush=True)


# ----------------------------------------------------------------------------- main bench

def bench(args):
    emu = EmulatorProcess(['--channels', 'x,y', '--pace', args.pace], executable=EMULATOR)
    hosts = {}
    try:
        for axis in ('x', 'y'):
            hosts[axis] = subprocess.Popen(
                [sys.executable, '-u', __file__, '--host-axis', axis, '--port', str(emu.port),
                 '--seconds', str(args.seconds), '--watchdog-ms', str(args.watchdog_ms)],
                stdout=subprocess.PIPE, text=True)
        time.sleep(5.0)     # imports and compilation (not measured)
        pids = {'emulator': emu.proc.pid, **{f'host {a}': p.pid for a, p in hosts.items()}}
        cpu0 = {k: cpu_seconds(pid) for k, pid in pids.items()}
        w0 = time.monotonic()
        time.sleep(max(1.0, args.seconds - 6.0))
        cpu1 = {k: cpu_seconds(pid) for k, pid in pids.items()}
        window = time.monotonic() - w0
        results = {}
        for axis, p in hosts.items():
            out, _ = p.communicate(timeout=args.seconds + 60)
            results[axis] = json.loads(out.strip().splitlines()[-1])
    finally:
        for p in hosts.values():
            if p.poll() is None:
                p.kill()
        emu.stop()
    late_events = sum(e.get('new', 0) for e in emu.events if e['event'] == 'late_commands')
    overruns = sum(e.get('skipped_ticks', 0) for e in emu.events if e['event'] == 'overrun')
    trips = sum(1 for e in emu.events if e['event'] == 'watchdog_trip')
    print(f'\ndevice link bench: pace {args.pace}, {args.seconds:g} s, watchdog '
          f'{args.watchdog_ms:g} ms, mm circle on x and y (load average '
          f'{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)')
    print('axis  ticks     late/M   no-cmd/M  stale/M  rtt median  p99      max      '
          'loop rate  faults')
    for axis, r in results.items():
        n = max(r['samples'], 1)
        rtt = r['round_trip']
        no_command = r['missed_ticks'] + r['stale_samples']
        print(f'{axis:<5} {r["samples"]:<9d} {r["late_commands"] / n * 1e6:<8.0f} '
              f'{no_command / n * 1e6:<9.0f} {r["stale_samples"] / n * 1e6:<8.0f} '
              f'{rtt["median"] * 1e6:<7.0f} us {rtt["p99"] * 1e6:<6.0f} us '
              f'{rtt["max"] * 1e6:<6.0f} us {r["achieved_rate"]:<8.0f}   {r["faults"]}')
        for reason in r['fault_reasons'][:2]:
            print(f'      fault: {reason}')
    print('CPU over the window: ' + ', '.join(
        f'{k} {(cpu1[k] - cpu0[k]) / window * 100:.0f} %' for k in pids))
    print(f'emulator: {trips} watchdog trips, {late_events} late commands, {overruns} ticks '
          f'skipped by its own overruns')
    print('axis state age at a subscriber: not measured (this bench runs the loops without '
          'ROS)')


# ----------------------------------------------------------------------------- faults

def fault_host_kill(args):
    """SIGKILL the host while it moves; the device's watchdog trip and the drift after."""
    emu = EmulatorProcess(['--channels', 'x', '--pace', args.pace], executable=EMULATOR)
    code = ('import sys, time\n'
            'sys.argv = sys.argv[:1]\n'
            f'sys.path.insert(0, {os.path.dirname(__file__)!r})\n'
            'from bench_device_link import make_loop\n'
            f'loop, backend = make_loop({emu.port}, "x", {args.watchdog_ms * 1e-3})\n'
            'loop.start()\n'
            'loop.move_to(5e-3, 1e-3)\n'
            'print("moving", flush=True)\n'
            'time.sleep(60)\n')
    host = subprocess.Popen([sys.executable, '-u', '-c', code], stdout=subprocess.PIPE,
                            text=True)
    try:
        host.stdout.readline()
        time.sleep(0.3)
        before = emu.report('x')
        mark = len(emu.events)
        host.send_signal(signal.SIGKILL)
        trip = emu.wait_for('watchdog_trip', timeout=5.0, after=mark)
        time.sleep(0.1)
        settled = emu.report('x')
        time.sleep(1.0)
        after = emu.report('x')
    finally:
        host.kill()
        emu.stop()
    if trip is None or not before or before.get('armed') is not True:
        print(f'host SIGKILL: no trip seen after the kill (the axis was not moving: '
              f'{before})')
        return
    print(f'host SIGKILL while moving ({args.pace}): watchdog trip '
          f'{trip["since_last_command_ms"]:.3f} ms after the last command (timeout '
          f'{trip["timeout_ms"]:g} ms) at {abs(before["velocity"]) * 1e3:.2f} mm/s; the '
          f'slide stopped {abs(settled["position_m"] - trip["position_m"]) * 1e9:.1f} nm '
          f'past the trip position (within 0.1 s) and drifted '
          f'{abs(after["position_m"] - settled["position_m"]) * 1e9:.2f} nm in the second '
          f'after; clamp signal {after["clamp_signal"]:g} V')


def fault_device_kill(args):
    """Kill the emulator under a holding axis; time to the fault; restart; reset_fault."""
    emu = EmulatorProcess(['--channels', 'x', '--pace', 'lockstep'], executable=EMULATOR)
    port = emu.port
    loop, backend = make_loop(port, 'x', 0.5, sample_timeout=0.05)
    loop.start()
    backend.set_zero(0.0)
    time.sleep(0.5)
    before = loop.snapshot().fault
    emu.kill()
    t0 = time.monotonic()
    wait_until(lambda: loop.snapshot().mode == MODE_FAULT, 5.0)
    detected = time.monotonic() - t0
    reason = loop.snapshot().fault
    emu = EmulatorProcess(['--channels', 'x', '--pace', 'lockstep', '--port', str(port)],
                          executable=EMULATOR)
    try:
        message = loop.reset_fault()
        refused = (f'; NOTE: the axis had faulted before the kill: {before[:80]}'
                   if before else '')
        print(f'device killed (sample_timeout 50 ms): axis FAULT after '
              f'{detected * 1e3:.1f} ms ({reason[:90]}...); '
              f'after a restart reset_fault: "{message[:60]}..."; homed {backend.homed}; '
              f'notice: "{backend.notice}"{refused}')
    finally:
        loop.stop()
        emu.stop()


def fault_lossy_link(args):
    """5 % dropped and 1 % corrupted frames: counted, and the axis keeps tracking."""
    emu = EmulatorProcess(['--channels', 'x', '--pace', 'lockstep', '--drop', '0.05',
                           '--corrupt', '0.01'], executable=EMULATOR)
    loop, backend = make_loop(emu.port, 'x', 0.5, sample_timeout=1.0)
    try:
        loop.start()
        t, x, _ = regime_profile('um', 1000.0)
        loop.send_trajectory(loop.now() + 0.2 + t, x + loop.snapshot().setpoint)
        errors = []
        t_end = time.monotonic() + 15.0
        while time.monotonic() < t_end and loop.now() < t[-1] + 0.4:
            s = loop.snapshot()
            errors.append(s.error)
            if s.mode == MODE_FAULT:
                break
            time.sleep(0.005)
        c = backend.link.counters
        snap = loop.snapshot()
        rms = np.sqrt(np.mean(np.square(errors)))
        print(f'5 % drop + 1 % corruption (lockstep): {c.samples} samples, '
              f'{c.sequence_gaps} sequence gaps, {c.crc_errors} CRC failures, '
              f'{c.resent_commands} re-sent commands; fault: "{snap.fault or "none"}"; '
              f'RMS following error over the um circle {rms * 1e9:.1f} nm')
    finally:
        loop.stop()
        emu.stop()


def fault_stall(args):
    """Stall the device for 50 ms: the axis faults; the clamp goes to 0 V."""
    emu = EmulatorProcess(['--channels', 'x', '--pace', args.pace], executable=EMULATOR)
    loop, backend = make_loop(emu.port, 'x', args.watchdog_ms * 1e-3)
    try:
        loop.start()
        time.sleep(0.5)
        was = loop.snapshot().fault
        mark = len(emu.events)
        t0 = time.monotonic()
        emu.command('stall 50')
        wait_until(lambda: loop.snapshot().mode == MODE_FAULT, 5.0)
        detected = time.monotonic() - t0
        trip = emu.wait_for('watchdog_trip', timeout=2.0, after=mark)
        state = emu.report('x')
        seen = (f'seen ({trip["since_last_command_ms"]:.1f} ms after the last command)'
                if trip else 'not seen')
        print(f'stall 50 ms ({args.pace}): axis FAULT after {detected * 1e3:.1f} ms '
              f'("{loop.snapshot().fault[:70]}..."), device watchdog trip {seen}'
              f', clamp signal {state["clamp_signal"]:g} V'
              f'{"; note: the axis had faulted before the stall: " + was[:60] if was else ""}')
    finally:
        loop.stop()
        emu.stop()


def fault_hash(args):
    emu = EmulatorProcess(['--channels', 'x', '--layout-hash', '0x12345678'],
                          executable=EMULATOR)
    try:
        backend = DeviceBackend('127.0.0.1', emu.port, 'x')
        try:
            backend.configure(AxisParameters())
            print('layout hash mismatch: NOT refused')
        except BackendError as exc:
            print(f'layout hash mismatch: refused at configure: "{exc}"')
    finally:
        emu.stop()


# ----------------------------------------------------------------------------- version 2

class StreamHost:
    """A minimal scripted streaming host for one channel (protocol version 2, no ROS)."""

    def __init__(self, port, channel, index, lookahead_ticks):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(('127.0.0.1', 0))
        self.sock.connect(('127.0.0.1', port))
        self.sock.setblocking(False)
        self.channel, self.index = channel, index
        self.lookahead = lookahead_ticks
        self.seq = self.ack = self.token = 0
        self.rx_bytes = self.tx_bytes = self.rx_frames = self.tx_frames = 0
        self.batches = 0
        self.lost = 0
        self.last_batch_seq = None
        self.last = None
        self.max_lateness_us = 0
        self.blocks = {}            # block_seq -> (first_tick, positions, flags, sent at)
        self.block_seq = 0
        self.sent_end = -1          # last tick sent
        self.profile = None
        self.last_send = 0.0

    def send(self, message):
        self.seq += 1
        tick = self.last.first_tick if self.last else 0
        data = dp.encode(dp.Frame(message, self.index, self.token, self.seq, self.ack, tick))
        self.sock.send(data)
        self.last_send = time.monotonic()
        self.tx_bytes += len(data)
        self.tx_frames += 1

    def receive(self):
        out = []
        while True:
            try:
                data = self.sock.recv(2048)
            except BlockingIOError:
                return out
            frame = dp.decode_or_none(dp.decode, data, lambda crc: None)
            if frame is None:
                continue
            self.rx_bytes += len(data)
            self.rx_frames += 1
            self.ack = frame.seq
            if isinstance(frame.message, dp.SampleBatch):
                self._batch(frame.message)
            out.append(frame)

    def _batch(self, b):
        if self.last_batch_seq is not None and dp.seq_gap(self.last_batch_seq, b.batch_seq) > 0:
            self.lost += dp.seq_gap(self.last_batch_seq, b.batch_seq)
        self.last_batch_seq = b.batch_seq
        self.last = b
        self.batches += 1
        self.max_lateness_us = max(self.max_lateness_us, b.lateness_us)

    def request(self, message, answer_type, timeout=5.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.send(message)
            end = time.monotonic() + 0.05
            while time.monotonic() < end:
                select.select([self.sock], [], [], 0.01)
                for f in self.receive():
                    if isinstance(f.message, answer_type):
                        return f
        raise RuntimeError(f'{self.channel}: no answer to {type(message).__name__}')

    def start(self):
        self.token = 0
        ack = self.request(dp.Hello(dp.PROTOCOL_VERSION, 0, dp.LAYOUT_HASH, 1, self.channel),
                           dp.HelloAck)
        self.token = ack.session
        self.index = ack.channel
        result = self.request(dp.StreamConfig(), dp.StreamConfigAck).message
        assert result.result == dp.RESULT_OK, result

    def arm(self):
        self.request(dp.ClearFault(), dp.Reply)
        assert self.request(dp.Arm(), dp.Reply).message.result == dp.RESULT_OK

    def plan(self, times, positions, rate):
        """Put the profile on the tick grid, 60 ms after the last batch, from the hold."""
        b = self.last
        held = b.setpoint[b.count - 1]
        n = int(times[-1] * rate)
        self.first_tick = b.first_tick + b.count + 600
        self.profile = held + np.interp(np.arange(n) / rate, times, positions) - positions[0]
        self.sent_end = self.first_tick - 1

    def pump(self):
        """Keep the lookahead queued; resend what the device did not take."""
        b = self.last
        if b is None or self.profile is None:
            return
        now = time.monotonic()
        for seq in [q for q in self.blocks if q > b.last_block_seq][:4]:
            first, pos, flags, sent = self.blocks[seq]
            if now - sent > 0.02 and first > b.first_tick + b.count + 20:
                # not applied 20 ms after sending: lost (or refused after a loss), resent
                self.blocks[seq] = (first, pos, flags, now)
                self.send(dp.setpoint_block(seq, first, pos, flags))
        if now - self.last_send > 0.01:
            self.send(dp.Heartbeat())       # the link stays alive between blocks
        horizon = b.first_tick + b.count - 1 + self.lookahead
        end = self.first_tick + len(self.profile) - 1
        while self.sent_end < min(horizon, end):
            first = self.sent_end + 1
            i = first - self.first_tick
            pos = self.profile[i:i + dp.BLOCK_TICKS]
            flags = dp.BLOCK_END if first + len(pos) - 1 >= end else 0
            self.block_seq += 1
            self.blocks[self.block_seq] = (first, pos, flags, time.monotonic())
            self.send(dp.setpoint_block(self.block_seq, first, pos, flags))
            self.sent_end = first + len(pos) - 1
        for s in [s for s in self.blocks if s < b.last_block_seq - 50]:
            del self.blocks[s]


def bench_streaming(args):
    """Run two streaming channels in realtime: emulator CPU and lateness, bytes per second."""
    emu = EmulatorProcess(['--channels', 'x,y', '--pace', args.pace], executable=EMULATOR)
    rate = 10_000.0
    try:
        hosts = [StreamHost(emu.port, name, i, int(args.lookahead_ms * rate / 1e3))
                 for i, name in enumerate(('x', 'y'))]
        for h in hosts:
            h.start()               # both configured before either is armed: no silence
        for h in hosts:
            h.arm()
        # every armed host answers every batch (lockstep) until both hold, then plans
        while any(h.last is None or h.last.stream_state != dp.STREAM_IDLE for h in hosts):
            select.select([h.sock for h in hosts], [], [], 0.005)
            for h in hosts:
                h.receive()
                h.send(dp.Heartbeat())
        for h, axis in zip(hosts, ('x', 'y')):
            times, positions = circle(axis, args.seconds)
            h.plan(times, positions, rate)
        emu_pid = emu.proc.pid
        cpu0, host0, w0 = cpu_seconds(emu_pid), time.process_time(), time.monotonic()
        counts0 = [(h.rx_bytes, h.tx_bytes, h.rx_frames, h.tx_frames) for h in hosts]
        while time.monotonic() - w0 < args.seconds:
            select.select([h.sock for h in hosts], [], [], 0.002)
            for h in hosts:
                h.receive()
                h.pump()
        window = time.monotonic() - w0
        cpu = (cpu_seconds(emu_pid) - cpu0) / window
        host_cpu = (time.process_time() - host0) / window
        report = {h.channel: emu.report(h.channel) for h in hosts}
    finally:
        emu.stop()
    underruns = [e for e in emu.events if e['event'] == 'underrun']
    holds = [e for e in emu.events if e['event'] in ('link_hold', 'safe_state', 'loop_fault')]
    for e in holds[:4]:
        print('  ', json.dumps(e)[:300])
    slips = [e for e in emu.events if e['event'] == 'clock_slip']
    print(f'\nstreaming device bench (protocol 2): pace {args.pace}, {window:.1f} s, mm circle '
          f'on x and y, lookahead {args.lookahead_ms:g} ms (load average '
          f'{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)')
    print('axis  batches  lost  underruns  late/dup/refused blocks  max lateness  '
          'rx B/s    tx B/s   rx fr/s  tx fr/s')
    for h, c0 in zip(hosts, counts0):
        b = h.last
        print(f'{h.channel:<5} {h.batches:<8d} {h.lost:<5d} {b.underruns:<10d} '
              f'{b.late_blocks}/{b.duplicate_blocks}/{b.refused_blocks:<18} '
              f'{h.max_lateness_us / 1e3:<7.2f} ms   {(h.rx_bytes - c0[0]) / window:<9.0f} '
              f'{(h.tx_bytes - c0[1]) / window:<8.0f} {(h.rx_frames - c0[2]) / window:<8.0f} '
              f'{(h.tx_frames - c0[3]) / window:<8.0f}')
    print(f'emulator CPU {cpu * 100:.0f} % of one core; clock slip '
          f'{slips[-1]["total_ms"] if slips else 0.0:g} ms in {len(slips)} slips; '
          f'{len(underruns)} underruns, {len(holds)} holds/faults; scripted host CPU '
          f'{host_cpu * 100:.0f} %')
    for name, r in report.items():
        if r:
            print(f'  {name}: {r.get("stream_state")}, max lateness {r.get("max_lateness_ms")} '
                  f'ms, clock slip {r.get("clock_slip_ms")} ms')


SCENARIOS = {'hash': fault_hash, 'device-kill': fault_device_kill,
             'lossy': fault_lossy_link, 'stall': fault_stall, 'host-kill': fault_host_kill}


def main():
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--seconds', type=float, default=60.0)
    parser.add_argument('--pace', choices=('realtime', 'lockstep'), default='realtime')
    parser.add_argument('--watchdog-ms', type=float, default=2.0)
    parser.add_argument('--faults', action='store_true', help='run the fault scenarios')
    parser.add_argument('--streaming', action='store_true',
                        help='protocol 2: two channels streamed by a scripted host (no ROS)')
    parser.add_argument('--lookahead-ms', type=float, default=50.0,
                        help='with --streaming: setpoints queued ahead on the device, ms')
    parser.add_argument('--scenario', action='append', choices=sorted(SCENARIOS),
                        help='with --faults: only these scenarios (repeatable)')
    parser.add_argument('--host-axis', help=argparse.SUPPRESS)
    parser.add_argument('--port', type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if not EMULATOR:
        sys.exit('piezoworm_device_emulator is not installed: run make setup and source env.sh')
    if args.host_axis:
        host_main(args)
    elif args.streaming:
        bench_streaming(args)
    elif args.faults:
        for name in args.scenario or SCENARIOS:
            SCENARIOS[name](args)
    else:
        bench(args)


if __name__ == '__main__':
    main()
