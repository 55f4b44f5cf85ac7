"""
Record the stage's topics to a rosbag2 directory in MCAP storage.

    from piezoworm_ros.lab.recording import BagRecorder
    with BagRecorder('run1') as rec:    # records until the block ends
        ...                             # drive the stage
    print(rec.counts)                   # messages written per topic

The bag is written with ``rosbags`` (pure Python, maintained; it writes the rosbag2
directory itself, ``metadata.yaml`` included, with the MCAP storage plugin and each topic's
message definition embedded as its schema), so ``ros2 bag info/play``, PlotJuggler and
Foxglove open it; :mod:`piezoworm_ros.lab.bag` reads it back through the same type system.
Messages are taken raw (CDR, as published; no deserialisation in the recorder), stamped with
their receive time and written by a writer thread, so that a subscription callback never
waits for the disk.

What is recorded (:func:`wanted_topics`): per axis ``/<axis>/samples`` (every control
sample, once the axis node publishes it), ``/<axis>/state`` and ``/<axis>/trajectory`` (the
setpoints the stage streams), ``/<stage>/state``, ``/diagnostics``, and the jobs: goals given
as topics (``/<stage>/profile``, ``/<stage>/path``), each action's goal status stream
(``/<stage>/<action>/_action/status``: every goal's id, acceptance stamp and end status) and
its feedback (``.../_action/feedback``). Goals and results of actions travel as services,
which a recorder does not see.
The graph is scanned every ``SCAN_PERIOD`` so a topic that appears later is recorded from
then on. Each subscription has the reliability of the topic's publishers and a deep queue.
"""

from __future__ import annotations

import importlib
import json
import os
from pathlib import Path
import queue
import shutil
import threading
import time
from typing import Callable, Iterable, Sequence

from ament_index_python.packages import get_package_share_directory
from piezoworm_ros.core.threads import start_thread
from piezoworm_ros.lab.bag import ACTIONS, bag_typestore, RecordingError
from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.network import configure_dds
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

__all__ = ['BagRecorder', 'wanted_topics']

SCAN_PERIOD = 0.5  # s between scans of the ROS graph for topics to record
QUEUE_DEPTH = 1000  # messages a subscription keeps while the recorder catches up


def wanted_topics(axes: Sequence[str] = ('x', 'y'), stage: str = 'stage') -> list[str]:
    """List the topics a recording of the stage holds (see the module docstring)."""
    topics = []
    for a in axes:
        topics += [f'/{a}/samples', f'/{a}/state', f'/{a}/trajectory']
    topics += [f'/{stage}/state', '/diagnostics', f'/{stage}/profile', f'/{stage}/path']
    topics += [f'/{stage}/{action}/_action/{stream}' for action in ACTIONS
               for stream in ('status', 'feedback')]
    return topics


def _message_class(type_name: str):
    pkg, kind, name = type_name.split('/')
    module = importlib.import_module(f'{pkg}.{kind}')
    if kind == 'action' and name.endswith('_FeedbackMessage'):
        return getattr(module, name[:-len('_FeedbackMessage')]).Impl.FeedbackMessage
    return getattr(module, name)


_SEPARATOR = '=' * 80 + '\n'


def action_feedback_definition(type_name: str) -> tuple[str, str]:
    """
    Return (definition, RIHS01 hash) of an action's ``<Action>_FeedbackMessage`` type.

    The definition is the ``ros2msg`` text rosbag2 embeds (the message, then each nested
    type after a separator line), made from the installed ``.action`` file; the hash is
    rosidl's own, from the installed type description (``<Action>.json``).
    """
    pkg, _, name = type_name.split('/')
    action = name[:-len('_FeedbackMessage')]
    share = Path(get_package_share_directory(pkg)) / 'action'
    feedback = (share / f'{action}.action').read_text().split('---')[2].strip()
    hashes = json.loads((share / f'{action}.json').read_text())['type_hashes']
    rihs01 = next(h['hash_string'] for h in hashes if h['type_name'] == type_name)
    nested = f'{pkg}/action/{action}_Feedback'
    text = (f'unique_identifier_msgs/UUID goal_id\n{nested} feedback\n'
            f'{_SEPARATOR}MSG: {nested}\n{feedback}\n'
            f'{_SEPARATOR}MSG: unique_identifier_msgs/UUID\nuint8[16] uuid\n')
    return text, rihs01


class BagRecorder:
    """
    Records the stage's topics into a new bag directory ``path`` (see the module docstring).

    Parameters
    ----------
    path : path-like
        The bag directory to create (must not exist).
    axes, stage : names of the axis nodes and of the stage node.
    topics : iterable of str, optional
        Topics to record instead of :func:`wanted_topics`.
    on_topic : callable, optional
        Called with (topic, type name) when the recording of a topic starts (from the
        recorder's thread).
    replace : bool
        Replace an existing bag at ``path`` (a folder with a ``metadata.yaml``; anything
        else there is refused).

    """

    def __init__(self, path: str | os.PathLike, axes: Sequence[str] = ('x', 'y'),
                 stage: str = 'stage', topics: Iterable[str] | None = None,
                 on_topic: Callable[[str, str], None] | None = None,
                 replace: bool = False) -> None:
        self.path = Path(path)
        self.axes, self.stage = tuple(axes), stage
        if replace and (self.path / 'metadata.yaml').is_file():
            shutil.rmtree(self.path)
        self.topics = list(topics) if topics is not None else wanted_topics(axes, stage)
        self._on_topic = on_topic
        self._typestore = bag_typestore()
        try:
            self._writer = Writer(self.path, version=Writer.VERSION_LATEST,
                                  storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except WriterError as exc:
            raise RecordingError(str(exc)) from None
        self._connections: dict[str, object] = {}
        self._counts: dict[str, int] = {}
        self._queue: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._closed = False
        self._write_error: Exception | None = None
        self._writer_thread = start_thread(self._write_loop, name='bag_writer')
        self._start_node()

    # ------------------------------------------------------------------ ROS side

    def _start_node(self) -> None:
        configure_dds()   # DDS on loopback unless the user's profile says otherwise
        # the caller decides what SIGINT/SIGTERM do (piezoworm record: close the bag); a
        # recorder never closed closes its bag at interpreter exit, its node then
        self._ros = RosOwner(on_exit=self.close, signal_handler_options=SignalHandlerOptions.NO)
        try:
            self.node = self._ros.create_node(f'piezoworm_recorder_{os.getpid()}',
                                              start_parameter_services=False,
                                              enable_rosout=False)
            self._subscriptions = {}
            self._scan()
            self._timer = self.node.create_timer(SCAN_PERIOD, self._scan)
            self._ros.spin(self.node, name='bag_recorder')
        except Exception:
            self._ros.close()
            raise

    def _qos(self, topic: str):
        infos = self.node.get_publishers_info_by_topic(topic)
        reliable = bool(infos) and all(
            i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        latched = bool(infos) and all(
            i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
        return QoSProfile(
            depth=QUEUE_DEPTH,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)

    def _scan(self) -> None:
        """Subscribe to every wanted topic that has a publisher and no subscription yet."""
        graph = dict(self.node.get_topic_names_and_types())
        for topic in self.topics:
            if topic in self._subscriptions or not graph.get(topic):
                continue
            if not self.node.get_publishers_info_by_topic(topic):
                continue
            type_name = graph[topic][0]
            try:
                msg_class = _message_class(type_name)
            except (ImportError, AttributeError, ValueError):
                continue
            with self._lock:
                self._counts.setdefault(topic, 0)
            self._queue.put(('connection', topic, type_name))
            self._subscriptions[topic] = self.node.create_subscription(
                msg_class, topic, lambda data, topic=topic: self._on_message(topic, data),
                self._qos(topic), raw=True)
            if self._on_topic is not None:
                self._on_topic(topic, type_name)

    def _on_message(self, topic: str, data: bytes) -> None:
        self._queue.put(('message', topic, (time.time_ns(), data)))

    # ------------------------------------------------------------------ writer side

    def _write_loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            kind, topic, payload = item
            try:
                if kind == 'connection' and payload.endswith('_FeedbackMessage'):
                    msgdef, rihs01 = action_feedback_definition(payload)
                    self._connections[topic] = self._writer.add_connection(
                        topic, payload, msgdef=msgdef, rihs01=rihs01)
                elif kind == 'connection':
                    self._connections[topic] = self._writer.add_connection(
                        topic, payload, typestore=self._typestore)
                else:
                    self._writer.write(self._connections[topic], *payload)
                    with self._lock:
                        self._counts[topic] += 1
            except Exception as exc:  # keep going; close() reports the first one
                if self._write_error is None:
                    self._write_error = exc

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, by topic (topics subscribed to, even with none)."""
        with self._lock:
            return dict(self._counts)

    def close(self) -> dict[str, int]:
        """
        Stop recording, write what was received and close the bag (idempotent).

        Returns the message counts by topic; raises :class:`RecordingError` if a message
        could not be written.
        """
        if self._closed:
            return self.counts
        self._closed = True
        try:
            self._ros.close()
        finally:
            self._queue.put(None)
            self._writer_thread.join()
            self._writer.close()
        if self._write_error is not None:
            raise RecordingError(f'{self.path}: a message could not be written: '
                                 f'{self._write_error}')
        return self.counts

    def close_with_report(self) -> str:
        """Close the bag, write its report beside it; a line saying where both are."""
        # the report (numpy, plots) only when asked for: `piezoworm record` stays light
        from piezoworm_ros.lab.report import default_report_dir, write_report
        total = sum(self.close().values())
        index = write_report(self.path, default_report_dir(self.path), self.axes, self.stage)
        return f'bag {self.path} ({total} messages), report {index}'

    def __enter__(self) -> BagRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
