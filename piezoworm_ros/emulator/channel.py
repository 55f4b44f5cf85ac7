"""One channel of the emulated device: the plant, its encoder and index mark, the outputs."""

from __future__ import annotations

import math

import numpy as np
from piezoworm_ros.core.device import protocol as dp
from piezoworm_ros.core.model.index_mark import IndexMark
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.model.plant import PiezowormPlant

REST_VELOCITY = 1e-12         # m/s: below it a disarmed plant is at rest (not stepped)
_NOISE_BLOCK = 4096


class Channel:
    """One channel: plant, encoder (with index mark), outputs, session and latched fault."""

    def __init__(self, index: int, name: str, params: AxisParameters, seed: int,
                 index_position: float, initial_position: float,
                 limit_switches: tuple[float, float] = (-math.inf, math.inf)) -> None:
        self.index = index
        self.limit_switches = limit_switches   # (low, high) on the scale, m
        self.name = name
        self.params = params
        self.resolution = params.encoder.resolution
        self.noise_std = params.encoder.noise_std
        self.rng = np.random.default_rng(seed)
        self.noise = np.zeros(_NOISE_BLOCK)
        self.noise_index = _NOISE_BLOCK
        self.safe_extender = params.supervisor.initial_extender_signal
        self.plant = PiezowormPlant(params.plant, params.amplifier, params.sample_time,
                                    extender_signal=self.safe_extender, clamp_signal=0.0)
        # compile (or load) the plant kernel now, not on the first tick
        self.plant.step(self.safe_extender, 0.0)
        self.plant.reset(self.safe_extender, 0.0, slide_position=initial_position)
        self.mark = IndexMark(index_position, self.resolution)
        self.amplifier_fault = False
        self.stuck_count: int | None = None
        self.power_up()

    def power_up(self) -> None:
        """State after power-up: no session, safe outputs, FAULT_POWER_UP latched, counter 0."""
        self.token = 0
        self.address: tuple | None = None
        self.hello_nonce = 0      # the nonce of the HELLO that opened the session
        self.seq_out = 0
        self.last_seq_in = 0
        self.config: dp.Config | None = None
        self.armed = False
        #: the streaming mode's state (:mod:`.streaming`; None: per-tick mode); a power-up
        #: loses it with the zero the loop's homing set
        self.stream = None
        self.fault = dp.FAULT_POWER_UP
        self.watchdog_tripped = False
        self.extender_out = self.safe_extender
        self.clamp_out = 0.0
        self.ramp = False
        self.commanded_tick = -1
        self.last_command = 0.0
        self.late = 0
        self.foreign = 0
        self.reported_late = 0
        self.reported_foreign = 0
        self.stuck_count = None
        self.count_offset = self.raw_count(0.0)
        self.mark.rearm()
        self.index_count = 0
        self.last_latched = 0

    @property
    def ticking(self) -> bool:
        """Armed in per-tick mode: a SAMPLE and a COMMAND every tick."""
        return self.armed and self.stream is None

    def raw_count(self, noise: float) -> int:
        return int(math.floor((self.plant.slide_position + noise) / self.resolution + 0.5))

    def latch(self) -> int:
        """Latch the encoder count now (noise drawn per latch, as the sim backend)."""
        if self.stuck_count is not None:
            return self.stuck_count
        if self.noise_index >= _NOISE_BLOCK:
            self.noise = self.rng.standard_normal(_NOISE_BLOCK) * self.noise_std
            self.noise_index = 0
        noise = self.noise[self.noise_index]
        self.noise_index += 1
        return self.raw_count(noise) - self.count_offset

    def status(self) -> int:
        s = 0
        if self.armed:
            s |= dp.STATUS_ARMED
        if self.config is not None:
            s |= dp.STATUS_CONFIGURED
        if self.fault != dp.FAULT_NONE:
            s |= dp.STATUS_FAULT_LATCHED
        if self.watchdog_tripped:
            s |= dp.STATUS_WATCHDOG_TRIPPED
        if self.amplifier_fault:
            s |= dp.STATUS_AMPLIFIER_FAULT
        if self.mark.latched:
            s |= dp.STATUS_INDEX_LATCHED
        x = self.plant.slide_position
        if x <= self.limit_switches[0]:
            s |= dp.STATUS_LIMIT_NEGATIVE
        if x >= self.limit_switches[1]:
            s |= dp.STATUS_LIMIT_POSITIVE
        return s

    def at_rest(self) -> bool:
        """Plant still and the amplifiers at their targets: a tick would change nothing."""
        q = self.plant.state
        amp = self.params.amplifier
        return (abs(q[1]) < REST_VELOCITY and abs(q[3]) < REST_VELOCITY
                and abs(q[5]) < REST_VELOCITY
                and abs(q[6] - min(max(self.extender_out * amp.gain, 0.0),
                                   amp.max_output_voltage)) < 1e-9
                and abs(q[7] - min(max(self.clamp_out * amp.gain, 0.0),
                                   amp.max_output_voltage)) < 1e-9)

    def step(self, sample_rate: float) -> None:
        """
        Advance the plant over one tick with the outputs held (the ramp of the safe state).

        A channel that is not armed and at rest is not stepped (nothing would change), which
        keeps an idle emulator cheap.
        """
        if not self.armed and not self.ramp and self.at_rest():
            return
        if self.ramp and self.config is not None:
            target = self.config.extender_safe
            delta = self.config.ramp_rate / sample_rate
            if abs(target - self.extender_out) <= delta:
                self.extender_out, self.ramp = target, False
            else:
                self.extender_out += math.copysign(delta, target - self.extender_out)
        before = self.plant.slide_position
        self.plant.step(self.extender_out, self.clamp_out)
        if self.mark.update(before, self.plant.slide_position):
            self.index_count = self.mark.count - self.count_offset
