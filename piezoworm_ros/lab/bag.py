"""
The stage's rosbag2 (MCAP) bags as the recorder writes them and the report reads them.

    from piezoworm_ros.lab.bag import read_bag
    for topic, stamp_ns, msg in read_bag('run1'):
        ...

Bags are read with ``rosbags`` (pure Python), through the type store of ROS 2 Jazzy plus
``piezoworm_interfaces`` (:func:`bag_typestore`); the messages are deserialised with the
definitions embedded in the bag. :mod:`piezoworm_ros.lab.recording` writes them,
:mod:`piezoworm_ros.lab.report` reads them; this module needs no ROS context.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Iterator

from ament_index_python.packages import get_package_share_directory
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag2 import ReaderError
from rosbags.typesys import get_types_from_msg, get_typestore, Stores

__all__ = ['ACTIONS', 'RecordingError', 'bag_typestore', 'read_bag']

#: The stage's actions, whose goal status and feedback streams a recording holds.
ACTIONS = ('move_to', 'follow_profile', 'home')


class RecordingError(RuntimeError):
    """A bag cannot be written or read."""


def bag_typestore():
    """
    Return the rosbags type store of ROS 2 Jazzy plus ``piezoworm_interfaces``.

    The project's messages are read from their installed ``.msg`` files, so that the bag
    embeds the real definitions.
    """
    store = get_typestore(Stores.ROS2_JAZZY)
    share = Path(get_package_share_directory('piezoworm_interfaces')) / 'msg'
    types = {}
    for path in sorted(share.glob('*.msg')):
        types.update(get_types_from_msg(path.read_text(),
                                        f'piezoworm_interfaces/msg/{path.stem}'))
    store.register(types)
    return store


def read_bag(path: str | os.PathLike,
             topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, object]]:
    """
    Yield ``(topic, receive time ns, message)`` of a bag in time order.

    Messages are deserialised with the definitions embedded in the bag (``rosbags`` message
    classes, with the fields of the ROS messages).
    """
    try:
        with AnyReader([Path(path)], default_typestore=bag_typestore()) as reader:
            wanted = None if topics is None else set(topics)
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            for conn, stamp, raw in reader.messages(connections=conns):
                yield conn.topic, stamp, reader.deserialize(raw, conn.msgtype)
    except (AnyReaderError, ReaderError, FileNotFoundError) as exc:
        raise RecordingError(f'{path}: not a readable bag ({exc})') from None
