"""
``piezoworm``: the stage from a shell, on a plain machine (no ``ros2`` command needed).

    piezoworm up [--backend sim|device] [--config FILE]   start x, y, stage; Ctrl-C stops them
    piezoworm state [--watch] [--timeout S]               one line per axis and the stage
    piezoworm home
    piezoworm move X Y [--speed V] [--tolerance L]        lengths in m or 1mm, 500um, 20nm
    piezoworm follow FILE                                 CSV of t, x, y or a JSON trajectory
    piezoworm stop
    piezoworm record BAG [--duration S]                   rosbag2 (MCAP) until Ctrl-C / SIGTERM
    piezoworm report BAG [--out DIR]                      plots, table, index.html

Every command that talks to the stage uses :class:`piezoworm_ros.lab.client.StageClient`. An error
is one line on stderr (``piezoworm CMD: error: ...``) and a non-zero exit status: 1 for a
failed request, 2 for bad arguments, 130 after Ctrl-C. Long operations show a progress bar on
stderr. DDS stays on this machine: the package's loopback profile unless the user names one
(:func:`piezoworm_ros.ros.network.configure_dds`, docs/network.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path
import signal
import sys
import threading
import time
from typing import Callable

from piezoworm_ros.core.errors import PiezowormError
from piezoworm_ros.core.units import format_length as fmt_len, parse_length, parse_speed
from piezoworm_ros.ros.network import configure_dds

# Each command imports what only it needs (ROS, numpy, rich, the client, the recorder, the
# report) when it runs, so that `piezoworm --help` and a usage error answer at once.

__all__ = ['main']

EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class CliError(PiezowormError):
    """A command failed; the message is the one line printed."""


class _Parser(argparse.ArgumentParser):
    """argparse with errors as one line (no usage dump) and exit status 2."""

    def error(self, message: str):  # noqa: D102 (argparse's signature)
        sys.stderr.write(f'{self.prog}: error: {message} (see {self.prog} --help)\n')
        sys.exit(EXIT_USAGE)


def _units(parse: Callable[[str], float]) -> Callable[[str], float]:
    def convert(text: str) -> float:
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    convert.__name__ = parse.__name__.replace('parse_', '')
    return convert


def _console():
    from rich.console import Console
    return Console(stderr=True)


def _stop_on_signals() -> threading.Event:
    """Return an event set by SIGINT or SIGTERM (instead of KeyboardInterrupt / termination)."""
    stop = threading.Event()

    def handler(signum, frame):
        stop.set()
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


# ----------------------------------------------------------------------------- commands

def cmd_up(args) -> int:
    """Start x, y and stage as processes, wait until ready, stop them on Ctrl-C / SIGTERM."""
    from piezoworm_ros.lab.launch_free import stage_node_set

    config = Path(args.config) if args.config else _installed_config()
    if not config.is_file():
        raise CliError(f'no such config file: {config}')
    stop = _stop_on_signals()
    backend = {'backend': args.backend}
    nodes = stage_node_set(config, stage=args.stage, axis_parameters={'x': backend, 'y': backend},
                           log_dir=args.log_dir)
    print(f'starting x, y ({args.backend} backend) and {args.stage} with {config} '
          f'(logs in {nodes.log_dir}) ...', flush=True)
    try:
        with _console().status('waiting for the nodes (the first start compiles the '
                               'simulation, ~20 s)'):
            began = time.monotonic()
            nodes.start()
    except (RuntimeError, FileNotFoundError) as exc:
        # the reason is usually the last line a node that exited wrote
        dead = [n for n in nodes.nodes if n.proc is not None and not n.running]
        nodes.stop()
        last = ([ln for ln in dead[0].log().splitlines() if ln.strip()] or [''])[-1] if dead \
            else ''
        raise CliError(str(exc).splitlines()[0] + (f': {last.strip()}' if last else '')
                       + f' (logs in {nodes.log_dir})') from None
    print(f'ready after {time.monotonic() - began:.1f} s; Ctrl-C stops the nodes', flush=True)
    while not stop.wait(0.2):
        dead = [n.name for n in nodes.nodes if not n.running]
        if dead:
            statuses = nodes.stop()
            raise CliError(f'node {dead[0]} exited with status {statuses[dead[0]]} '
                           f'(log {nodes[dead[0]].log_path})')
    statuses = nodes.stop()
    bad = {n: s for n, s in statuses.items() if s != 0}
    if bad:
        raise CliError(f'nodes exited with {bad} (logs in {nodes.log_dir})')
    print('nodes stopped', flush=True)
    return 0


def _installed_config() -> Path:
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory('piezoworm_ros')) / 'config' / 'stage.yaml'
    except Exception:  # not installed: this checkout's config
        return Path(__file__).resolve().parents[2] / 'config' / 'stage.yaml'


def _client(args, axis_states: bool = False):
    """Return a StageClient; the axis states only for the commands that print them."""
    from piezoworm_ros.lab.client import StageClient
    return StageClient(stage=args.stage, timeout=args.timeout, axis_states=axis_states)


def _state_lines(snap) -> list[str]:
    from piezoworm_ros.lab.client import mode_name
    lines = []
    for name, s in snap.axes.items():
        fault = f'  fault: {s.fault}' if s.fault else ''
        lines.append(f'{name:<6} {mode_name(type(s), s.mode):<9}'
                     f' position {fmt_len(s.position):>10}  setpoint {fmt_len(s.setpoint):>10}'
                     f'  error {fmt_len(s.error):>10}'
                     f'  switches {s.switch_count}{"" if s.homed else "  not homed"}{fault}')
    st = snap.stage
    fault = f'  fault: {st.fault}' if st.fault else ''
    lines.append(f'{"stage":<6} {snap.mode_name:<9} x {fmt_len(st.x)}, y {fmt_len(st.y)}'
                 f'  tracking error {fmt_len(st.tracking_error)}  last RMS {fmt_len(st.rms_error)}'
                 f'  progress {st.progress:.0%}{fault}')
    return lines


def cmd_state(args) -> int:
    """
    Print the axes' and the stage's state once, or until Ctrl-C with --watch.

    On a terminal the lines are refreshed in place (5 Hz); otherwise a block of lines is
    printed every second.
    """
    with _client(args, axis_states=True) as client:
        snap = client.state(args.timeout)
        if not args.watch:
            print('\n'.join(_state_lines(snap)))
            return 0
        from rich.console import Console
        from rich.live import Live
        from rich.text import Text
        stop = _stop_on_signals()
        console = Console()
        if not console.is_terminal:
            while True:
                print('\n'.join(_state_lines(client.state(args.timeout))) + '\n', flush=True)
                if stop.wait(1.0):
                    return 0
        with Live(Text('\n'.join(_state_lines(snap))), refresh_per_second=5,
                  console=console) as live:
            while not stop.wait(0.2):
                live.update(Text('\n'.join(_state_lines(client.state(args.timeout)))))
    return 0


def _run_job(client, job, what: str, progress_of: Callable[[object], float] | None):
    """
    Wait for ``job``, with a progress bar on a terminal; Ctrl-C / SIGTERM cancel it.

    Returns the job's result; raises its StageClientError, or KeyboardInterrupt once the
    canceled job has ended.
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    stop = _stop_on_signals()
    console = _console()
    columns = [TextColumn(what)]
    if progress_of is not None:
        columns += [BarColumn(), TextColumn('{task.percentage:>3.0f} %')]
    with Progress(*columns, TimeElapsedColumn(), console=console, transient=True,
                  disable=not console.is_terminal) as bar:
        task = bar.add_task(what, total=1.0 if progress_of is not None else None)
        while not job.done():
            if stop.wait(0.05):
                job.cancel()
                raise KeyboardInterrupt
            feedback = job.feedback()
            if feedback is not None and progress_of is not None:
                bar.update(task, completed=min(1.0, max(0.0, progress_of(feedback))))
    return job.result(0.0)


def cmd_home(args) -> int:
    """Home the axes (``/stage/home``): reference their zero."""
    with _client(args) as client:
        client.wait_ready(args.timeout)
        res = _run_job(client, client.home_async(args.direction, args.speed), 'homing', None)
        print(res.message)   # 'homed x index at ... mm, y index at ... mm'
    return 0


def cmd_move(args) -> int:
    """Move to X Y."""
    with _client(args) as client:
        start = client.wait_ready(args.timeout).stage
        distance = max(1e-12, ((args.x - start.setpoint_x) ** 2
                               + (args.y - start.setpoint_y) ** 2) ** 0.5)
        job = client.move_to_async(args.x, args.y, max_velocity=args.speed,
                                   tolerance=args.tolerance)
        res = _run_job(client, job, f'move to ({fmt_len(args.x)}, {fmt_len(args.y)})',
                       lambda fb: 1.0 - fb.remaining / distance)
        print(f'{res.message}: at ({fmt_len(res.final_x)}, {fmt_len(res.final_y)}), error '
              f'{fmt_len(res.final_error)}, {res.elapsed:.3f} s')
    return 0


def cmd_follow(args) -> int:
    """Follow the profile in FILE."""
    from piezoworm_ros.core.planning.profile_file import read_profile
    t, x, y = read_profile(args.file)
    with _client(args) as client:
        client.wait_ready(args.timeout)
        job = client.follow_async((t, x, y))
        res = _run_job(client, job, f'{Path(args.file).name} ({t[-1] - t[0]:.3g} s)',
                       lambda fb: fb.progress)
        print(f'{res.status}: RMS {fmt_len(res.rms_error)}, max {fmt_len(res.max_error)} (eq. 11) '
              f'over {res.duration:.3g} s, {res.samples} samples')
    return 0


def cmd_stop(args) -> int:
    """Abort the stage's job and hold."""
    with _client(args) as client:
        res = client.stop(args.timeout)
        print(res.message or 'stopped')
    return 0


def cmd_record(args) -> int:
    """Record until Ctrl-C, SIGTERM or --duration."""
    from piezoworm_ros.lab.recording import BagRecorder
    stop = _stop_on_signals()
    print(f'recording to {args.bag} (Ctrl-C stops)', flush=True)
    recorder = BagRecorder(args.bag, stage=args.stage,
                           on_topic=lambda topic, kind: print(f'  + {topic} ({kind})',
                                                              flush=True))
    try:
        deadline = time.monotonic() + args.duration if args.duration else None
        while not stop.wait(0.2):
            if deadline is not None and time.monotonic() >= deadline:
                break
    finally:
        counts = recorder.close()
    total = sum(counts.values())
    print(f'wrote {args.bag}: {total} messages on {len(counts)} topics')
    for topic, n in sorted(counts.items()):
        print(f'  {topic:<40} {n}')
    return 0


def cmd_report(args) -> int:
    """Write plots, a table and index.html from BAG."""
    from piezoworm_ros.lab.report import default_report_dir, write_report
    index = write_report(args.bag, args.out or default_report_dir(args.bag), stage=args.stage)
    print(f'wrote {index}')
    return 0


# ----------------------------------------------------------------------------- parser

def build_parser() -> argparse.ArgumentParser:
    """Build the ``piezoworm`` argument parser."""
    length, speed = _units(parse_length), _units(parse_speed)
    parser = _Parser(prog='piezoworm', description='The piezoworm stage from a shell (no ros2 '
                     'command needed). Lengths in m, or with a unit: 1mm, 500um, 20nm.')
    sub = parser.add_subparsers(dest='command', required=True, parser_class=_Parser)

    def command(name, func, help_text, timeout=30.0):
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(func=func)
        p.add_argument('--timeout', type=float, default=timeout,
                       help=f's to wait for the stage (default {timeout:g})')
        p.add_argument('--stage', default='stage', help='stage node name (default stage)')
        return p

    p = command('up', cmd_up, 'start x, y and stage as processes; Ctrl-C stops them', 60.0)
    p.add_argument('--backend', choices=['sim', 'device'], default='sim')
    p.add_argument('--config', help='parameters file (default: the installed stage.yaml)')
    p.add_argument('--log-dir', help='folder for the node logs (default: a temporary one)')
    p = command('state', cmd_state, 'the state of each axis and of the stage', 5.0)
    p.add_argument('--watch', action='store_true', help='refresh until Ctrl-C')
    p = command('home', cmd_home, 'reference the axes (x, then y) on their index marks', 120.0)
    p.add_argument('--direction', type=int, choices=[-1, 0, 1], default=0,
                   help="search direction, +1 or -1 (default 0: each axis' default, +1)")
    p.add_argument('--speed', type=speed, default=0.0,
                   help="search speed, m/s or 1mm/s (default: each axis' homing_velocity)")
    p = command('move', cmd_move, 'move to X Y (m, or with a unit: 1mm, 500um, 20nm)')
    p.add_argument('x', type=length, metavar='X')
    p.add_argument('y', type=length, metavar='Y')
    p.add_argument('--speed', type=speed, default=0.0,
                   help="m/s or 1mm/s (default: the axes' limits)")
    p.add_argument('--tolerance', type=length, default=0.0,
                   help="m or 100nm (default: the stage's)")
    p = command('follow', cmd_follow, 'follow a profile: CSV of t, x, y or a JSON trajectory')
    p.add_argument('file', metavar='FILE')
    command('stop', cmd_stop, "abort the stage's job and hold")
    p = command('record', cmd_record, "record the stage's topics to a rosbag2 (MCAP) BAG")
    p.add_argument('bag', metavar='BAG')
    p.add_argument('--duration', type=float, default=0.0, help='s (default: until Ctrl-C)')
    p = command('report', cmd_report, 'plots, a table and index.html from a recorded BAG')
    p.add_argument('bag', metavar='BAG')
    p.add_argument('--out', help='folder (default: BAG_report beside the bag)')
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one ``piezoworm`` command; returns the exit status."""
    args = build_parser().parse_args(argv)
    prog = f'piezoworm {args.command}'
    try:
        configure_dds()   # before any command's rclpy.init, and for the nodes `up` starts
        return args.func(args)
    except KeyboardInterrupt:
        sys.stderr.write(f'{prog}: interrupted\n')
        return EXIT_INTERRUPTED
    except (PiezowormError, OSError, RuntimeError, ValueError) as exc:
        text = ' '.join(str(exc).split('\n')[0].split()) or type(exc).__name__
        sys.stderr.write(f'{prog}: error: {text}\n')
        return EXIT_FAILED


if __name__ == '__main__':
    sys.exit(main())
