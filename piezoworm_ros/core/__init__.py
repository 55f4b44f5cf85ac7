"""
ROS-free core of piezoworm_ros: plant, amplifiers, encoder, controller, planner, metrics.

Nothing in this package imports rclpy or ROS messages; the nodes are a thin layer on top.

The compiled kernels (numba, ``cache=True``) call each other across modules, and numba's
cache only notices changes to the file that defines the cached function itself. So that
an edited or upgraded kernel is never run from a stale cache, the cache directory is named
after a hash of every kernel source file (``$PIEZOWORM_NUMBA_CACHE`` or
``$XDG_CACHE_HOME/piezoworm_ros``, default ``~/.cache/piezoworm_ros``). numba is not
imported here (a driver that imports only :mod:`piezoworm_ros.core.backends.base` stays light):
the directory goes to ``NUMBA_CACHE_DIR``, which numba reads when it is first imported.
"""

import hashlib
import os
from pathlib import Path
import sys

_KERNEL_SOURCES = ('model/plant.py', 'model/hysteresis.py', 'model/lab_model.py',
                   'simulation.py', 'control/controller.py')


def _kernel_cache_dir() -> str:
    digest = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for name in _KERNEL_SOURCES:
        digest.update((here / name).read_bytes())
    base = os.environ.get('PIEZOWORM_NUMBA_CACHE') or os.path.join(
        os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache'),
        'piezoworm_ros')
    return os.path.join(base, 'numba-' + digest.hexdigest()[:16])


def _configure_numba_cache() -> None:
    if 'numba' in sys.modules:   # imported already: too late for the environment
        import numba.core.config
        numba.core.config.CACHE_DIR = _kernel_cache_dir()
    else:
        os.environ['NUMBA_CACHE_DIR'] = _kernel_cache_dir()


_configure_numba_cache()
