"""
``piezoworm_device_emulator``: the emulated device as a program (see :mod:`.device`).

Options set the channels, the pacing, the plant and the link faults; ``--clock`` (lockstep
only) publishes the device time on ``/clock``. Events go to stdout as JSON lines, run-time
commands (:mod:`.commands`) come from stdin, one per line, and from ``--at T:COMMAND``.
"""

import argparse
import gc
import math
import queue
import signal
import sys

from piezoworm_ros.core.axis.pacer import set_fifo
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.errors import ParameterError, PiezowormError
from piezoworm_ros.core.model.index_mark import DEFAULT_INDEX_POSITION
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.simulation import DEFAULT_CARRIED_MASS
from piezoworm_ros.core.threads import start_thread
from piezoworm_ros.emulator.commands import CommandInterpreter
from piezoworm_ros.emulator.device import DEFAULT_PORT, DeviceEmulator
from piezoworm_ros.emulator.link import LinkFaults

#: SCHED_FIFO priority of the device loop by default (the axis nodes' stream threads: 10)
DEFAULT_PRIORITY = 20


def _read_stdin(lines: queue.SimpleQueue) -> None:
    for line in sys.stdin:
        lines.put(line)


def _parse_pair(text: str) -> tuple[float, float]:
    low, sep, high = text.partition(',')
    pair = (float(low), float(high)) if sep else (math.nan, math.nan)
    if not (pair[0] < pair[1]):
        raise argparse.ArgumentTypeError(f'want LOW,HIGH with LOW < HIGH (m), got {text!r}')
    return pair


def _parse_at(text: str) -> tuple[float, str]:
    at, sep, command = text.partition(':')
    if not sep or not command.strip():
        raise argparse.ArgumentTypeError(f'--at wants T:COMMAND, got {text!r}')
    return float(at), command.strip()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='piezoworm_device_emulator',
        description='The piezoworm stage I/O device (docs/device_protocol.md) over UDP on '
                    '127.0.0.1, driving the simulated plant; events as JSON lines on stdout, '
                    'run-time commands on stdin.')
    parser.add_argument('--port', type=int, default=DEFAULT_PORT,
                        help=f'UDP port on 127.0.0.1 (default {DEFAULT_PORT}; 0: any free port)')
    parser.add_argument('--channels', default='x,y',
                        help='comma-separated channel names, one or two (default x,y; the '
                             'first is the lower axis carrying the second)')
    parser.add_argument('--pace', choices=('realtime', 'lockstep'), default='realtime')
    parser.add_argument('--clock', action='store_true',
                        help='publish the device time on /clock (ROS, lockstep only): nodes '
                             'on use_sim_time then run on the device ticks')
    parser.add_argument('--clock-period', type=float, default=1e-3,
                        help='device time between /clock messages, s (default 1e-3)')
    parser.add_argument('--index-position', type=float, default=DEFAULT_INDEX_POSITION,
                        help='index mark position on the scale, m (default 1e-3)')
    parser.add_argument('--initial-position', type=float, default=0.0,
                        help='slide position at start, m (the encoder counts from 0 there)')
    parser.add_argument('--limit-switches', type=_parse_pair, default=(-math.inf, math.inf),
                        metavar='LOW,HIGH',
                        help='end-of-travel switches on the scale, m: the status bits are set '
                             'at or beyond them (default: none)')
    parser.add_argument('--carried-mass', type=float, default=DEFAULT_CARRIED_MASS,
                        help='mass of the upper axis on the lower slide, kg')
    parser.add_argument('--seed', type=int, default=0, help='encoder noise and fault seed')
    parser.add_argument('--param', action='append', default=[], metavar='NAME=VALUE',
                        help='an AxisParameters flat name for every channel, e.g. '
                             'encoder.noise_std=1e-9 (repeatable)')
    for name, what in (('drop', 'drop'), ('corrupt', 'flip one bit of'),
                       ('duplicate', 'send twice'), ('reorder', 'swap with the next')):
        parser.add_argument(f'--{name}', type=float, default=0.0, metavar='RATE',
                            help=f'probability to {what} each frame (0-1)')
    parser.add_argument('--delay-ms', type=float, default=0.0,
                        help='added delay of device -> host frames, ms')
    parser.add_argument('--at', type=_parse_at, action='append', default=[],
                        metavar='T:COMMAND',
                        help='run a run-time command T s after start, e.g. "2.5:stall 50" '
                             '(repeatable)')
    parser.add_argument('--protocol-version', type=int, default=dp.PROTOCOL_VERSION,
                        help='protocol version to claim (tests of the version check)')
    parser.add_argument('--layout-hash', type=lambda s: int(s, 0), default=dp.LAYOUT_HASH,
                        help='layout hash to claim (tests of the layout check)')
    parser.add_argument('--device-id', type=int, default=1)
    parser.add_argument('--realtime-priority', type=int, default=DEFAULT_PRIORITY,
                        metavar='N',
                        help='SCHED_FIFO priority of the device loop in realtime pace '
                             '(1-99; 0: normal scheduling; default '
                             f"{DEFAULT_PRIORITY}, above the axis nodes' stream threads; "
                             'lockstep: normal): the board it stands in for is a realtime '
                             'target; without the privilege it runs on normal scheduling '
                             'and its "started" event says so')
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the emulator until SIGINT, SIGTERM or ``quit``; 2 for bad options."""
    args = build_parser().parse_args(argv)
    try:
        if not 0 <= args.realtime_priority <= 99:
            raise ParameterError(f'--realtime-priority must be in 0-99, got '
                                 f'{args.realtime_priority}')
        flat = {}
        for item in args.param:
            key, sep, value = item.partition('=')
            if not sep:
                raise ParameterError(f'--param wants NAME=VALUE, got {item!r}')
            flat[key] = value.lower() == 'true' if value.lower() in ('true', 'false') \
                else float(value)
        params = AxisParameters.from_flat(flat)
        emulator = DeviceEmulator(
            [c.strip() for c in args.channels.split(',') if c.strip()], port=args.port,
            pace=args.pace, params=params, carried_mass=args.carried_mass, seed=args.seed,
            index_position=args.index_position, initial_position=args.initial_position,
            limit_switches=args.limit_switches,
            faults=LinkFaults(args.drop, args.corrupt, args.duplicate, args.reorder,
                              args.delay_ms * 1e-3),
            protocol_version=args.protocol_version, layout_hash=args.layout_hash,
            device_id=args.device_id)
        if args.clock:
            if args.pace != 'lockstep':
                raise ParameterError('--clock needs --pace lockstep (in realtime the wall '
                                     'clock is the ROS clock)')
            if not (math.isfinite(args.clock_period) and 0.0 < args.clock_period <= 1.0):
                raise ParameterError(f'--clock-period must be in (0, 1] s, got '
                                     f'{args.clock_period!r}')
            # imported here: without --clock the emulator stays free of rclpy
            from piezoworm_ros.emulator.clock import RosClockPublisher
            emulator.ros_clock = RosClockPublisher(args.clock_period, params.sample_rate)
    except (PiezowormError, ValueError, OSError) as exc:
        print(f'piezoworm_device_emulator: {exc}', file=sys.stderr)
        return 2
    commands = CommandInterpreter(emulator)
    for at, command in args.at:
        commands.schedule(at, command)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: emulator.stop())
    start_thread(_read_stdin, args=(commands.lines,))
    gc.collect()
    gc.freeze()      # what start-up made is never scanned again (a device does not pause)
    # lockstep has no deadline, and a FIFO device polling for its host's next frame would
    # starve the host it waits for
    emulator.scheduling = (set_fifo(args.realtime_priority, 0)
                           if args.realtime_priority and args.pace == 'realtime'
                           else 'SCHED_OTHER')
    try:
        emulator.run(poll=commands.poll)
    finally:
        if emulator.ros_clock is not None:
            emulator.ros_clock.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
