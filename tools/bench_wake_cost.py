#!/usr/bin/env python3
"""
Benchmark (not a test): what one loop batch costs after a pause, against back to back.

    source env.sh && python tools/bench_wake_cost.py [--batches 400] [--repeats 3]

Runs the core's ``AxisLoop`` on the simulated backend in this thread (no ROS, no processes):
batches of 50 samples (5 ms at 10 kHz, as the loop process runs them), with 50 ms chunks of
a slow cosine streamed every 10 batches, as the stage streams. Between two batches the
thread does nothing (back to back), spins, or sleeps for each ``--pauses`` period. It prints
the median CPU time (``time.thread_time``) of one batch for each, and the ratio to back to
back. The work is the same, so a ratio above 1 is what the time between batches costs on
this machine: caches and predictors refilled after other work ran (other processes, or on a
virtual machine other guests of the host). Every process of the package pays it on every
wake-up, so on such a machine its CPU follows its wake-ups per second more than its work.
"""
import argparse
import statistics
import time

import numpy as np
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.loop import AxisLoop
from piezoworm_ros.core.backends.sim import SimulatedBackend
from piezoworm_ros.core.model.params import AxisParameters

SAMPLES_PER_BATCH = 50
CHUNK = 0.05          # s of trajectory per chunk, sent every CHUNK / batch period batches
AMPLITUDE = 5e-4      # m


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


class Stream:
    """An axis loop stepped here, fed chunks of a cosine that starts at rest at 0."""

    def __init__(self) -> None:
        params = AxisParameters()
        self.loop = AxisLoop(SimulatedBackend(params, seed=3), params, LoopLimits(), name='x')
        self.loop.step(SAMPLES_PER_BATCH)
        self.start = self.loop.now() + 0.01
        self.sent_until = self.start
        self.batches = 0
        self.batches_per_chunk = round(CHUNK / (SAMPLES_PER_BATCH * self.loop.sample_time))

    def _send(self) -> None:
        t = self.sent_until + np.arange(0.0, CHUNK + 1e-9, 1e-3)
        x = AMPLITUDE * (1.0 - np.cos(2.0 * np.pi * (t - self.start) / 20.0))
        self.loop.send_trajectory(list(t), list(x))
        self.sent_until += CHUNK

    def batch(self) -> float:
        """Return the CPU time (s) of one more batch, a chunk sent first when one is due."""
        if self.batches % self.batches_per_chunk == 0:
            self._send()
        self.batches += 1
        c0 = time.thread_time()
        self.loop.step(SAMPLES_PER_BATCH)
        return time.thread_time() - c0


def measure(stream: Stream, batches: int, pause) -> float:
    """Median CPU time of one batch (s), ``pause()`` between batches."""
    costs = []
    for _ in range(batches):
        costs.append(stream.batch())
        pause()
    return statistics.median(costs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--batches', type=int, default=400)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--pauses', type=float, nargs='+', default=[0.5, 1.0, 2.0, 4.0],
                        help='pauses between batches, ms')
    args = parser.parse_args()
    stream = Stream()
    cases = [('back to back', lambda: None)]
    for ms in args.pauses:
        cases.append((f'spin {ms:g} ms', lambda s=ms * 1e-3: _spin(s)))
        cases.append((f'sleep {ms:g} ms', lambda s=ms * 1e-3: time.sleep(s)))
    with open('/proc/loadavg') as f:
        load = f.read().split()[0]
    print(f'one axis loop batch ({SAMPLES_PER_BATCH} samples), median CPU of '
          f'{args.batches} batches, {args.repeats} rounds, load average {load}')
    results = {name: [] for name, _ in cases}
    for _ in range(args.repeats):
        for name, pause in cases:   # interleaved: a slow minute of the machine hits all
            results[name].append(measure(stream, args.batches, pause))
    base = statistics.median(results['back to back'])
    for name, values in results.items():
        value = statistics.median(values)
        print(f'  {name:14s} {value * 1e6:7.0f} us   x{value / base:4.2f}   '
              f'(rounds: {", ".join(f"{v * 1e6:.0f}" for v in values)})')


if __name__ == '__main__':
    main()
