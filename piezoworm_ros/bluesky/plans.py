"""
Plans for the stage and a simulated detector to scan it with.

:func:`fly_profile` flies a profile with a :class:`~piezoworm_ros.bluesky.devices.ProfileFlyer`
as ``bluesky.plans.fly`` does, the profile prepared first. :class:`SpotDetector` reads a
Gaussian spot at a point of the sample as the stage's readback sees it: a signal derived
(ophyd-async's ``derived_signal_r``) from the axes' readback signals, so a scan's documents
hold values that can be checked against the positions they were read at.
"""

from __future__ import annotations

import math
from typing import Any

import bluesky.plan_stubs as bps
import bluesky.plans as bp
import bluesky.preprocessors as bpp
from ophyd_async.core import derived_signal_r, StandardReadable
from ophyd_async.core import StandardReadableFormat as Format
from piezoworm_ros.bluesky.devices import ProfileFlyer, Stage

__all__ = ['fly_profile', 'spot_intensity', 'SpotDetector']


def fly_profile(flyer: ProfileFlyer, profile: Any, md: dict | None = None):
    """
    Fly ``profile`` (the forms ``ProfileFlyer.prepare`` takes) in one run; its uid.

    The flyer is staged, moves to the profile's first point (prepare), then
    ``bluesky.plans.fly`` kicks it off, completes and collects it: the run holds every
    sample and the result. Unstaged at the end, however the plan ends: ``RE.abort()`` or
    ``RE.stop()`` during the profile cancels it (the stage stops and holds).
    """
    @bpp.stage_decorator([flyer])   # unstaged however the plan ends: an abort cancels it
    def inner():
        yield from bps.prepare(flyer, profile, wait=True)
        return (yield from bp.fly([flyer], md={'plan_name': 'fly_profile', **(md or {})}))
    return (yield from inner())


def spot_intensity(x: float, y: float, x0: float, y0: float, width: float) -> float:
    """Return exp(-r^2 / (2 width^2)), r the distance of (x, y) from (x0, y0) (all m)."""
    return math.exp(-((x - x0) ** 2 + (y - y0) ** 2) / (2.0 * width ** 2))


class SpotDetector(StandardReadable):
    """
    A simulated point detector: a Gaussian spot of ``width`` m at (``x0``, ``y0``) m.

    Its ``intensity`` (hinted) is :func:`spot_intensity` of the stage's readbacks at the
    moment it is read.

    Parameters
    ----------
    stage : Stage
        The stage whose readbacks it follows.
    x0, y0, width : float
        The spot's centre and width (standard deviation), m.
    name : str
        The device's name.

    """

    def __init__(self, stage: Stage, x0: float, y0: float, width: float,
                 name: str = '') -> None:
        with self.add_children_as_readables(Format.HINTED_UNCACHED_SIGNAL):
            self.intensity = derived_signal_r(spot_intensity, x=stage.x.readback,
                                              y=stage.y.readback, x0=float(x0),
                                              y0=float(y0), width=float(width))
        super().__init__(name=name)
