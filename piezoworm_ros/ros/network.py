"""
Where DDS may go: the package's Fast DDS profile, applied before ``rclpy.init``.

Every process of the package calls :func:`configure_dds` before it creates its first ROS
context. Unless the user named a profile of their own (``FASTRTPS_DEFAULT_PROFILES_FILE``),
it points Fast DDS at the installed ``config/fastdds_loopback.xml``: UDP on 127.0.0.1 only,
no shared memory. Unless the user chose a discovery range, it sets
``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT``, the range under which rmw_fastrtps leaves
the transports to the profile (under ``LOCALHOST`` it adds a shared-memory transport of its
own). docs/network.md tells how a user overrides either.

Fast DDS reads the profile when the process creates its first participant, and without one
``SYSTEM_DEFAULT`` means every interface: so a process is never left with that range and no
profile, and a profile that names no file is refused. No rclpy here: importing this module
must not load the middleware.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import MutableMapping

from piezoworm_ros.core.errors import PiezowormError

#: the environment variable Fast DDS 2.x reads its XML profiles from
PROFILE_VARIABLE = 'FASTRTPS_DEFAULT_PROFILES_FILE'
#: the environment variable rcl reads the automatic discovery range from
RANGE_VARIABLE = 'ROS_AUTOMATIC_DISCOVERY_RANGE'
#: the range under which rmw_fastrtps leaves the transports to the profile
PROFILE_RANGE = 'SYSTEM_DEFAULT'
#: the package's profile, under ``share/piezoworm_ros/`` once installed
PROFILE_RELATIVE = Path('config') / 'fastdds_loopback.xml'
PACKAGE = 'piezoworm_ros'

__all__ = ['DdsConfigurationError', 'PROFILE_RANGE', 'PROFILE_VARIABLE', 'RANGE_VARIABLE',
           'configure_dds', 'loopback_profile']


class DdsConfigurationError(PiezowormError, RuntimeError):
    """The environment would let DDS leave this machine unasked, or names no profile file."""


def loopback_profile() -> Path:
    """
    Return the package's loopback profile: the installed one, else this checkout's.

    Returns
    -------
    pathlib.Path
        An existing file.

    Raises
    ------
    DdsConfigurationError
        Neither the installed profile nor the checkout's exists.

    """
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory(PACKAGE)) / PROFILE_RELATIVE)
    except (ImportError, LookupError, ValueError):  # not installed: this checkout's file
        pass
    candidates.append(Path(__file__).resolve().parents[2] / PROFILE_RELATIVE)
    for path in candidates:
        if path.is_file():
            return path
    raise DdsConfigurationError(
        f'the Fast DDS profile {PROFILE_RELATIVE} is missing (looked for '
        f'{", ".join(map(str, candidates))}): reinstall the package (make setup) or name a '
        f'profile in {PROFILE_VARIABLE}; without one DDS would use every network interface')


def configure_dds(environ: MutableMapping[str, str] | None = None, *,
                  override: bool = False) -> tuple[str, str]:
    """
    Set the Fast DDS profile and the discovery range in ``environ``, the user's winning.

    Call it before ``rclpy.init`` (the profile is read once per process, at its first
    participant), or on the environment given to a child process.

    Parameters
    ----------
    environ : mutable mapping, optional
        The environment to complete, default ``os.environ``.
    override : bool
        Replace whatever the user set by the package's profile and range (the test suite
        and CI, which must run on loopback whatever the developer's shell says).

    Returns
    -------
    tuple of str
        The profile file and the discovery range now in ``environ``.

    Raises
    ------
    DdsConfigurationError
        The user's profile names no file, or the package's profile is missing and the user
        named none.

    """
    env = os.environ if environ is None else environ
    if override:
        env.pop(PROFILE_VARIABLE, None)
        env.pop(RANGE_VARIABLE, None)
    profile = env.get(PROFILE_VARIABLE, '')
    if profile:
        if not Path(profile).is_file():
            raise DdsConfigurationError(
                f'{PROFILE_VARIABLE}={profile!r} is not a file: Fast DDS would fall back '
                f'to every network interface; fix or unset it (docs/network.md)')
    else:
        profile = str(loopback_profile())   # raises rather than leave DDS without one
        env[PROFILE_VARIABLE] = profile
    if not env.get(RANGE_VARIABLE):
        env[RANGE_VARIABLE] = PROFILE_RANGE
    return env[PROFILE_VARIABLE], env[RANGE_VARIABLE]
