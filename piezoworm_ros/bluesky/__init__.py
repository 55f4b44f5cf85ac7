"""
The stage in Bluesky: ophyd-async devices, plans and a simulated detector (optional extra).

    from bluesky import RunEngine
    import bluesky.plans as bp
    from ophyd_async.core import init_devices
    from piezoworm_ros.bluesky import ProfileFlyer, SpotDetector, Stage

    RE = RunEngine()
    with init_devices():
        stage = Stage()                       # its own StageClient: stage.close() at the end
        spot = SpotDetector(stage, 0.0, 0.0, 20e-6)
        flyer = ProfileFlyer(stage)
    RE(bp.grid_scan([spot], stage.y, -50e-6, 50e-6, 5, stage.x, -50e-6, 50e-6, 5,
                    snake_axes=True))

Needs the ``bluesky`` extra (``pip install .[bluesky]``, ``requirements-bluesky.txt``); the
rest of the package never imports this one. docs/bluesky.md has the whole story.
"""

from piezoworm_ros.bluesky.devices import ProfileFlyer, Stage, StageAxis
from piezoworm_ros.bluesky.link import StageLink, StageMoveStopped
from piezoworm_ros.bluesky.plans import fly_profile, spot_intensity, SpotDetector

__all__ = ['fly_profile', 'ProfileFlyer', 'spot_intensity', 'SpotDetector', 'Stage',
           'StageAxis', 'StageLink', 'StageMoveStopped']
