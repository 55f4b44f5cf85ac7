"""
An out-of-tree backend, as a lab would write one: it knows only the base interface.

Registered through the ``piezoworm_ros.backends`` entry point of the dist-info beside it
(put this directory on ``PYTHONPATH``); not part of piezoworm_ros. The slide does not move:
every reading is the ``position`` setting, with ``STATUS_INDEX_LATCHED`` so a test can see
that the node runs on this backend's readings.
"""
from piezoworm_ros.core.backends.base import (AxisBackend, BackendParameter, HookResult, Reading,
                                              STATUS_INDEX_LATCHED)


class FixedSlideBackend(AxisBackend):
    """A slide held at ``position`` whatever is written."""

    parameters = {
        'position': BackendParameter(0.0, 'where the slide is, m', -1.0, 1.0),
        'port': BackendParameter('loopback', 'where the (pretend) device is'),
    }

    def _on_configure(self, settings, sample_rate):
        if settings['port'] != 'loopback':
            return HookResult.failure(f'no device at {settings["port"]!r}')
        self.position = float(settings['position'])
        self.writes = 0
        return HookResult.success()

    def _read(self, t):
        return Reading(self.position, STATUS_INDEX_LATCHED)

    def _write(self, t, extender_signal, clamp_signal):
        self.writes += 1
