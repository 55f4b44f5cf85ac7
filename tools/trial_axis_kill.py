"""
The SIGKILL trial: the x axis node killed mid-profile, the stage's goal must abort in time.

Starts x, y and the stage (config/stage.yaml) once as processes, then per trial: a y ramp
from where the axes hold through ``/stage/follow_profile`` (x holds), x's node killed with
SIGKILL ``--kill-after`` s into the motion, the time from the kill to the goal's result at
the client, whether it aborted naming x, then x started again and the stage ready again.
Prints each trial and the distribution (median, p90, max, count within ``--limit``); exits 1
unless every trial aborted within the limit with the axis named.

    python tools/trial_axis_kill.py [--trials 50] [--duration 1.5] [--kill-after 0.5]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
import sys
import tempfile
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
from piezoworm_interfaces.msg import AxisState  # noqa: E402
from piezoworm_ros.lab.client import StageClient, StageClientError  # noqa: E402
from piezoworm_ros.lab.launch_free import stage_node_set  # noqa: E402

CONFIG = REPO / 'config' / 'stage.yaml'
WAIT = 30.0            # s, bound on readiness, acceptance and results
NAMED = 'axis x: no state for'


def outcome(job, timeout: float):
    """Return the job's Result, succeeded or not; None if none came within ``timeout`` s."""
    try:
        return job.result(timeout)
    except StageClientError as exc:
        return exc.result


def moving(client: StageClient, axis: str, base: float, by: float, timeout: float) -> bool:
    """Wait until ``axis``' setpoint is more than ``by`` from ``base``; whether it was."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if abs(client.state().axes[axis].setpoint - base) > by:
            return True
        time.sleep(0.002)
    return False


def trial(nodes, client: StageClient, k: int, args) -> tuple[float, str]:
    """
    Run one trial; (seconds from the kill to the result, its status and message).

    nan seconds: the profile was refused or did not start moving, x was not killed (the
    message says why).
    """
    snap = client.state()
    x0, y0 = snap.axes['x'].setpoint, snap.axes['y'].setpoint
    t = np.linspace(0.0, args.duration, int(round(args.duration * 1000)) + 1)
    dy = args.distance if k % 2 == 0 else -args.distance    # there and back
    profile = (t, np.full(t.size, x0), y0 + dy * t / args.duration)
    deadline = time.monotonic() + WAIT
    while True:
        try:
            job = client.follow_async(profile).wait_accepted(WAIT)
            break
        except StageClientError as exc:
            # a loaded machine delivers states late, and the stage refuses jobs until they
            # come on time again: the trial waits for that, as a lab script would
            if 'clock offset' not in str(exc):
                raise
            if time.monotonic() > deadline:
                return math.nan, f'refused for {WAIT:g} s: {exc}'
            time.sleep(0.5)
    if not moving(client, 'y', y0, 5e-6, 10.0):
        res = outcome(job, 10.0)
        return math.nan, 'no motion' if res is None else f'{res.status}: {res.message}'
    time.sleep(args.kill_after)
    nodes['x'].proc.kill()
    killed = time.monotonic()
    res = outcome(job, 10.0)
    took = time.monotonic() - killed
    text = 'no result' if res is None else f'{res.status}: {res.message}'
    return took, text


def restart_x(nodes, client: StageClient) -> bool:
    """
    Start x again, wait until the stage holds with it, and move x by 1 um and back.

    The stage's stop before a job reaches the new x only once discovery has matched the
    stage's writer with the new node's reader: the moves (tried up to 5 times) show the
    channel up before the next trial. Returns whether one succeeded.
    """
    nodes['x'].proc.wait(5.0)
    nodes['x'].start()
    nodes['x'].wait_ready(nodes.ready_timeout)
    client.wait_ready(WAIT)
    deadline = time.monotonic() + WAIT    # its first states come before it is active
    while client.state().axes['x'].mode != AxisState.MODE_HOLDING:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    for attempt in range(5):
        snap = client.state()
        x0, y0 = snap.axes['x'].setpoint, snap.axes['y'].setpoint
        try:
            client.move_to(x0 + 1e-6, y0)
            client.move_to(x0, y0)
            return True
        except StageClientError as exc:
            print(f'  x restarted, warm-up move {attempt + 1} failed: {exc}', flush=True)
            client.wait_ready(WAIT)
            time.sleep(1.0)
    return False


def start_nodes(log_dir: Path):
    """Start x, y and the stage (a loaded machine starts a node slowly: 120 s each)."""
    nodes = stage_node_set(CONFIG, log_dir=log_dir, ready_timeout=120.0)
    try:
        nodes.start()
    except Exception:
        nodes.stop()
        raise
    return nodes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--trials', type=int, default=50)
    parser.add_argument('--duration', type=float, default=1.5, help='profile length, s')
    parser.add_argument('--distance', type=float, default=150e-6, help='y travel, m')
    parser.add_argument('--kill-after', type=float, default=0.5,
                        help='s from the motion start to the SIGKILL of x')
    parser.add_argument('--limit', type=float, default=0.5,
                        help='s from the kill to the abort at the client')
    args = parser.parse_args(argv)

    log_dir = Path(tempfile.mkdtemp(prefix='trial_axis_kill_'))
    nodes = start_nodes(log_dir)
    client = None
    took, bad, skipped, fresh = [], [], [], 0
    try:
        client = StageClient(timeout=WAIT, node_name='trial_axis_kill')
        client.wait_ready(WAIT)
        for k in range(args.trials):
            seconds, text = trial(nodes, client, k, args)
            if math.isnan(seconds):
                skipped.append(k)
                print(f'trial {k + 1}/{args.trials}: not run, the profile did not start '
                      f'({text})', flush=True)
                client.wait_ready(WAIT)
                continue
            named = text.startswith('aborted: ' + NAMED)
            took.append(seconds)
            if not named or seconds > args.limit:
                bad.append(k)
            print(f'trial {k + 1}/{args.trials}: {seconds * 1e3:.0f} ms, {text}', flush=True)
            if not restart_x(nodes, client):
                # the restarted x never took the stage's stops: a fresh set of nodes
                fresh += 1
                print('  the stage and y restarted too', flush=True)
                nodes.stop()
                nodes = start_nodes(log_dir / f'fresh_{fresh}')
                client.wait_ready(WAIT)
    finally:
        if client is not None:
            client.close()
        nodes.stop()
    if not took:
        print(f'no trial ran ({len(skipped)} profiles did not start; logs: {log_dir})')
        return 1
    a = np.asarray(took) * 1e3
    within = int(np.count_nonzero(np.asarray(took) <= args.limit))
    print(f'x SIGKILLed {args.kill_after:g} s into a {args.duration:g} s profile, '
          f'{len(took)} trials: kill to abort median {np.median(a):.0f} ms, '
          f'p90 {np.percentile(a, 90):.0f} ms, max {a.max():.0f} ms; '
          f'{within}/{len(took)} within {args.limit * 1e3:.0f} ms; '
          f'{len(took) - len(bad)}/{len(took)} within it and naming x; '
          f'{len(skipped)} profiles did not start; {fresh} times the restarted x took no '
          f'stop and every node was restarted (logs: {log_dir})')
    return 0 if not bad and not skipped else 1


if __name__ == '__main__':
    sys.exit(main())
