"""
The emulator's run-time commands: fault injection and reports, one command per line.

They come from stdin and from ``--at T:COMMAND`` and run between two ticks:
``drop RATE``, ``corrupt RATE``, ``duplicate RATE``, ``reorder RATE`` (each frame, either
direction), ``delay MS`` (device -> host), ``stall MS``, ``busy MS`` (read no frame, they
queue in the socket, while the ticks go on; 0 ends it), ``silence MS`` (send nothing; 0 ends
it), ``cut MS`` (lose every frame both ways), ``starve CH MS`` (a streaming channel ignores
the host's setpoint blocks, so its stream runs dry), ``reboot``, ``amp_fault CH``,
``amp_ok CH``, ``stuck CH``, ``unstuck CH``, ``report``, ``quit``. A command that does not
parse is an ``error`` event, never an exit.
"""

from __future__ import annotations

import queue
import time

from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.errors import PiezowormError
from piezoworm_ros.emulator.device import DeviceEmulator
from piezoworm_ros.emulator.link import LinkFaults


def _stream_report(ch, device: DeviceEmulator) -> dict:
    """Return a streaming channel's state and counters for the ``report`` command."""
    st = ch.stream
    if st is None:
        return {'mode': 'per-tick'}
    return {'mode': 'streaming', 'stream_state': dp.STREAM_STATE_NAMES[st.state],
            'buffer_end_tick': st.buffer_end_tick, 'last_block_seq': st.last_block_seq,
            'late_blocks': st.late_blocks, 'duplicate_blocks': st.duplicate_blocks,
            'refused_blocks': st.refused_blocks, 'underruns': st.underruns,
            'starved_blocks': device.starved_blocks,
            'max_lateness_ms': round(device.max_lateness * 1e3, 3),
            'clock_slip_ms': round(device.clock_slip * 1e3, 3)}


class CommandInterpreter:
    """
    Apply run-time commands to a :class:`DeviceEmulator`; :meth:`poll` is its run hook.

    Parameters
    ----------
    device : DeviceEmulator
        The device the commands act on.

    """

    def __init__(self, device: DeviceEmulator) -> None:
        self.device = device
        #: command lines to apply at the next poll (filled from stdin by a thread)
        self.lines: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.scheduled: list[tuple[float, str]] = []

    def schedule(self, at: float, command: str) -> None:
        """Run ``command`` ``at`` seconds after start."""
        self.scheduled.append((at, command))
        self.scheduled.sort()

    def poll(self, now: float) -> None:
        """Apply the scheduled commands that are due, then the lines that came."""
        while self.scheduled and self.scheduled[0][0] <= now - self.device.t_start:
            self.command(self.scheduled.pop(0)[1])
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                return
            self.command(line)

    def command(self, line: str) -> None:
        """Apply one run-time command: see the module docstring."""
        words = line.split()
        if not words:
            return
        name, args = words[0], words[1:]
        try:
            self._command(name, args)
        except (ValueError, KeyError, IndexError, PiezowormError) as exc:
            self.device.emit('error', command=line.strip(), reason=str(exc))

    def _command(self, name: str, args: list[str]) -> None:
        device = self.device
        now = device.clock()
        if name in ('drop', 'corrupt', 'duplicate', 'reorder', 'delay'):
            value = float(args[0]) * (1e-3 if name == 'delay' else 1.0)
            device.link.faults = LinkFaults(**{**vars(device.link.faults), name: value})
            device.emit('injected', **vars(device.link.faults))
        elif name == 'stall':
            ms = float(args[0])
            device.emit('stall', ms=ms)
            time.sleep(ms * 1e-3)       # everything stops, the socket buffer fills
        elif name == 'busy':
            ms = float(args[0])
            device.link.busy(now, ms * 1e-3)
            device.emit('busy', ms=ms)
        elif name == 'silence':
            ms = float(args[0])
            device.link.silence(now, ms * 1e-3)
            device.emit('silence', ms=ms)
        elif name == 'cut':
            ms = float(args[0])
            device.link.cut(now, ms * 1e-3)
            device.emit('cut', ms=ms)
        elif name == 'starve':
            ch = device.by_name[args[0]]
            if ch.stream is None:
                raise ValueError(f'channel {ch.name} is not in streaming mode')
            ms = float(args[1])
            ch.stream.starve_until = device.timer_now() + ms * 1e-3
            device.emit('starve', channel=ch.name, ms=ms)
        elif name == 'reboot':
            device.reboot(now)
        elif name in ('amp_fault', 'amp_ok', 'stuck', 'unstuck'):
            ch = device.by_name[args[0]]
            if name == 'amp_fault':
                ch.amplifier_fault = True
                device.latch_fault(ch, dp.FAULT_AMPLIFIER, text='amplifier fault input')
            elif name == 'amp_ok':
                ch.amplifier_fault = False
            elif name == 'stuck':
                ch.stuck_count = ch.latch()
            else:
                ch.stuck_count = None
            device.emit('injected', channel=ch.name, what=name)
        elif name == 'report':
            for ch in device.channels:
                device.emit('state', channel=ch.name, position_m=ch.plant.slide_position,
                            velocity=ch.plant.slide_velocity, extender_signal=ch.extender_out,
                            clamp_signal=ch.clamp_out, clamp_voltage=ch.plant.clamp_voltage,
                            armed=ch.armed, fault=ch.fault, late_commands=ch.late,
                            foreign_frames=ch.foreign, crc_errors=device.crc_errors,
                            **_stream_report(ch, device))
        elif name == 'quit':
            device.stop()
        else:
            raise ValueError(f'unknown command {name!r}')
