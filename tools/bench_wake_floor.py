#!/usr/bin/env python3
"""
Benchmark (not a test): how late this machine wakes a compiled realtime thread.

    python tools/bench_wake_floor.py [--seconds 60] [--period 0.01] [--priority 10]

Compiles (with ``cc``) and runs a C program that does nothing but sleep to absolute
``--period`` boundaries (``clock_nanosleep`` on ``CLOCK_MONOTONIC``, ``SCHED_FIFO``
``--priority`` when allowed, ``mlockall``), then prints how many wake-ups came more than 1 ms
late, the worst, and the CPU time the hypervisor took from this machine meanwhile (``steal``
in ``/proc/stat``). It is the floor under the axis loops' "late batches" of
``make bench-axis`` (a batch more than 1 ms behind its slot): run it beside the bench, same
period, to see whether a loop with no Python in it fares better on the same machine at the
same time.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile

SOURCE = r"""
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/mman.h>
#include <time.h>

static long long ns(const struct timespec *t) { return t->tv_sec * 1000000000LL + t->tv_nsec; }

int main(int argc, char **argv) {
    double seconds = atof(argv[1]), period = atof(argv[2]);
    int priority = atoi(argv[3]);
    int fifo = 0;
    if (priority > 0) {
        struct sched_param p = {.sched_priority = priority};
        fifo = sched_setscheduler(0, SCHED_FIFO, &p) == 0;
    }
    int locked = mlockall(MCL_CURRENT | MCL_FUTURE) == 0;
    long long step = (long long)(period * 1e9), n = (long long)(seconds / period);
    struct timespec t, now;
    clock_gettime(CLOCK_MONOTONIC, &t);
    long long due = ns(&t), late = 0, worst = 0;
    for (long long k = 0; k < n; k++) {
        due += step;
        t.tv_sec = due / 1000000000LL;
        t.tv_nsec = due % 1000000000LL;
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL);
        clock_gettime(CLOCK_MONOTONIC, &now);
        long long lateness = ns(&now) - due;
        if (lateness > 1000000LL) late++;
        if (lateness > worst) worst = lateness;
    }
    printf("%lld %lld %lld %d %d\n", n, late, worst, fifo, locked);
    return 0;
}
"""


def cpu_times() -> list[int]:
    """Return the machine's total CPU times from /proc/stat (user nice system idle ... steal)."""
    with open('/proc/stat') as f:
        return [int(v) for v in f.readline().split()[1:]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[1])
    parser.add_argument('--seconds', type=float, default=60.0, help='how long, s')
    parser.add_argument('--period', type=float, default=0.01, help='wake-up period, s')
    parser.add_argument('--priority', type=int, default=10,
                        help='SCHED_FIFO priority (0: normal scheduling)')
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        src, exe = os.path.join(tmp, 'sleeper.c'), os.path.join(tmp, 'sleeper')
        with open(src, 'w') as f:
            f.write(SOURCE)
        subprocess.run(['cc', '-O2', '-o', exe, src], check=True)
        before = cpu_times()
        out = subprocess.run([exe, str(args.seconds), str(args.period), str(args.priority)],
                             check=True, capture_output=True, text=True).stdout
        after = cpu_times()
    n, late, worst, fifo, locked = (int(v) for v in out.split())
    spent = [a - b for a, b in zip(after, before)]
    steal = 100.0 * spent[7] / max(1, sum(spent)) if len(spent) > 7 else float('nan')
    print(f'{n} wake-ups every {args.period * 1e3:g} ms over {args.seconds:g} s '
          f'({"SCHED_FIFO " + str(args.priority) if fifo else "normal scheduling"}, '
          f'{"memory locked" if locked else "memory not locked"}): {late} more than 1 ms late '
          f'({100.0 * late / max(1, n):.3f} %), worst {worst / 1e6:.3f} ms; steal '
          f'{steal:.1f} % of the CPU time, load average '
          f'{os.getloadavg()[0]:.2f} (1 min)')


if __name__ == '__main__':
    main()
