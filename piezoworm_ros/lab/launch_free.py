"""
Start the package's nodes as processes without ``launch``: for scripts and tests.

    from piezoworm_ros.lab.launch_free import NodeSet
    with NodeSet() as nodes:
        nodes.add('axis_node', 'x', parameters={'backend': 'sim'})
        nodes.add('axis_node', 'y')
        nodes.add('stage_node', 'stage', params_file='config/stage.yaml')
        nodes.start()          # starts them all, waits until each one is ready
        ...
    # leaving the block stops them: SIGINT, then SIGTERM, then SIGKILL after timeouts

:func:`stage_node_set` describes the whole stage (x, y, then the stage, ready once it holds),
as ``piezoworm up``, the demo and the tests start it.

Each node is the installed console script ``<prefix>/lib/piezoworm_ros/<executable>``
(where ``ros2 run`` looks), started as ``<exe> --ros-args -r __node:=NAME [--params-file F]
[-p key:=value ...]``. With a parameters file, ``parameters`` go into a second file under
the node's name instead of ``-p`` (``<log_dir>/<name>.parameters.yaml``): ROS applies ``-p``
as a ``/**`` entry, which the file's own section for the node overrides, so a ``-p`` would
be silently ignored there. The environment is of this process (or ``env``), completed by
:func:`piezoworm_ros.ros.network.configure_dds` (the package's loopback profile unless the
user named one: DDS does not leave this machine unasked), plus unbuffered output; stdout
and stderr go to ``<log_dir>/<name>.log``. A node is *ready* when its first
``/<name>/state`` message arrives (and, if given, ``ready_when(msg)`` holds); the message
type is found from the ROS graph. The default timeout is generous (60 s) because
numba compiles the simulation kernels on first use.
"""

from __future__ import annotations

import importlib
import json
import math
import os
from pathlib import Path
import signal
import subprocess
import tempfile
import time
from typing import Any, Callable, Mapping

from ament_index_python.packages import get_package_prefix
from piezoworm_interfaces.msg import StageState
from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.network import configure_dds
from rclpy.qos import QoSProfile, ReliabilityPolicy

PACKAGE = 'piezoworm_ros'
READY_TIMEOUT = 60.0  # s

__all__ = ['NodeProcess', 'NodeSet', 'executable_path', 'format_parameter', 'node_command',
           'stage_node_set', 'write_node_parameters', 'wait_for_message']


def executable_path(executable: str) -> Path:
    """Return the path of console script ``<prefix of piezoworm_ros>/lib/piezoworm_ros/<exe>``."""
    try:
        prefix = Path(get_package_prefix(PACKAGE))
    except Exception:  # not found through the ament index: this checkout's install/
        prefix = Path(__file__).resolve().parents[2] / 'install' / PACKAGE
    path = prefix / 'lib' / PACKAGE / executable
    if not path.is_file():
        raise FileNotFoundError(f'{path} not found: build the workspace (make setup)')
    return path


def format_parameter(value: Any) -> str:
    """Format a parameter value as the YAML text ``-p key:=value`` expects."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return {math.inf: '.inf', -math.inf: '-.inf'}.get(value, '.nan')
        text = repr(value)
        if 'e' in text and '.' not in text.split('e')[0]:
            mantissa, exponent = text.split('e')
            text = f'{mantissa}.0e{exponent}'
        elif '.' not in text and 'e' not in text:
            text += '.0'
        return text
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(format_parameter(v) for v in value) + ']'
    return json.dumps(str(value))  # quoted: YAML would read y, n, on, off as booleans


def node_command(executable: str, name: str, parameters: Mapping[str, Any] | None = None,
                 params_file: str | os.PathLike | None = None,
                 extra_ros_args: tuple[str, ...] = (),
                 overrides_file: str | os.PathLike | None = None) -> list[str]:
    """
    Build the command line that starts ``executable`` as node ``name``.

    With ``params_file`` and ``parameters``, ``overrides_file`` is where the parameters are
    written (:func:`write_node_parameters`; needed then), read after ``params_file``.
    """
    cmd = [str(executable_path(executable)), '--ros-args', '-r', f'__node:={name}']
    if params_file is not None:
        cmd += ['--params-file', str(params_file)]
        if parameters:
            if overrides_file is None:
                raise ValueError('node_command: parameters with a params_file need an '
                                 'overrides_file (a -p would lose to the file)')
            write_node_parameters(overrides_file, name, parameters)
            cmd += ['--params-file', str(overrides_file)]
            parameters = None
    for key, value in (parameters or {}).items():
        cmd += ['-p', f'{key}:={format_parameter(value)}']
    return cmd + list(extra_ros_args)


def write_node_parameters(path: str | os.PathLike, name: str,
                          parameters: Mapping[str, Any]) -> Path:
    """Write ``parameters`` (dotted names nested) as a parameters file section for ``name``."""
    tree: dict = {}
    for key, value in parameters.items():
        *groups, leaf = key.split('.')
        node = tree
        for group in groups:
            node = node.setdefault(group, {})
        node[leaf] = value

    def lines(branch: dict, indent: int) -> list[str]:
        out = []
        for key, value in branch.items():
            if isinstance(value, dict):
                out.append(f'{" " * indent}{key}:')
                out += lines(value, indent + 2)
            else:
                out.append(f'{" " * indent}{key}: {format_parameter(value)}')
        return out

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text('\n'.join([f'{name}:', '  ros__parameters:', *lines(tree, 4)]) + '\n')
    return path


def _describe_state(msg) -> str:
    """Say a state message's mode (by its constant's name) and fault, if it has them."""
    from piezoworm_ros.lab.client import mode_name   # only on this error's path
    parts = []
    mode = getattr(msg, 'mode', None)
    if mode is not None:
        parts.append(f'mode {mode_name(type(msg), mode)}')
    fault = getattr(msg, 'fault', '')
    if fault:
        parts.append(f'fault {fault!r}')
    return ', '.join(parts) if parts else repr(msg)[:300]


def _message_type(type_name: str):
    pkg, _, cls = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), cls)


def wait_for_message(topic: str, timeout: float, msg_type=None,
                     predicate: Callable[[Any], bool] | None = None,
                     alive: Callable[[], bool] | None = None,
                     on_reject: Callable[[Any], None] | None = None):
    """
    Wait for the first message on ``topic`` (satisfying ``predicate``); None after ``timeout``.

    Uses its own rclpy context, so it works whether or not the caller initialised rclpy.
    ``alive()`` returning False ends the wait early (the publisher's process died);
    ``on_reject(msg)`` is called with each message that arrived but failed ``predicate``.
    """
    got = []
    with RosOwner() as ros:   # the node (its DDS participant) destroyed before the context
        node = ros.create_node('launch_free_wait_%d' % os.getpid(),
                               enable_rosout=False, start_parameter_services=False)
        executor = ros.executor(node, events=False)
        deadline = time.monotonic() + timeout
        while msg_type is None and time.monotonic() < deadline:
            if alive is not None and not alive():
                return None
            types = dict(node.get_topic_names_and_types()).get(topic)
            if types:
                msg_type = _message_type(types[0])
                break
            executor.spin_once(timeout_sec=0.1)
        if msg_type is None:
            return None

        def on_msg(msg):
            if predicate is None or predicate(msg):
                got.append(msg)
            elif on_reject is not None:
                on_reject(msg)

        node.create_subscription(msg_type, topic, on_msg,
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        while not got and time.monotonic() < deadline:
            if alive is not None and not alive():
                return None
            executor.spin_once(timeout_sec=0.1)
        return got[0] if got else None


class NodeProcess:
    """One node started as a process (see the module docstring)."""

    def __init__(self, executable: str, name: str, parameters: Mapping[str, Any] | None = None,
                 params_file: str | os.PathLike | None = None,
                 extra_ros_args: tuple[str, ...] = (), env: Mapping[str, str] | None = None,
                 log_dir: str | os.PathLike | None = None,
                 ready_when: Callable[[Any], bool] | None = None) -> None:
        self.executable = executable
        self.name = name
        self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix='piezoworm_nodes_'))
        self.command = node_command(executable, name, parameters, params_file, extra_ros_args,
                                    self.log_dir / f'{name}.parameters.yaml')
        self.env = dict(os.environ if env is None else env)
        configure_dds(self.env)
        self.env['PYTHONUNBUFFERED'] = '1'
        self.log_path = self.log_dir / f'{name}.log'
        self.ready_when = ready_when
        self.proc: subprocess.Popen | None = None
        self.returncode: int | None = None

    def start(self) -> NodeProcess:
        """Start the process (does not wait)."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, 'w')
        try:
            self.proc = subprocess.Popen(self.command, env=self.env, stdout=log,
                                         stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        finally:
            log.close()
        return self

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log(self, tail: int = 4000) -> str:
        """Return the last ``tail`` characters of the node's output."""
        try:
            return self.log_path.read_text(errors='replace')[-tail:]
        except OSError:
            return ''

    def wait_ready(self, timeout: float = READY_TIMEOUT):
        """
        Wait for the node's first ``/<name>/state`` message; raise if it does not come.

        The error tells a node that published no state from one whose states never met
        ``ready_when`` (for the stage: one that never held, an axis in fault), with the last.
        """
        rejected = {'count': 0, 'last': None}

        def reject(state):
            rejected['count'] += 1
            rejected['last'] = state
        msg = wait_for_message(f'/{self.name}/state', timeout, predicate=self.ready_when,
                               alive=lambda: self.running, on_reject=reject)
        if msg is None:
            if not self.running:
                why = f'exited with status {self.proc.returncode}'
            elif rejected['count']:
                why = (f'{rejected["count"]} /{self.name}/state messages within {timeout:g} s, '
                       f'none ready; the last: {_describe_state(rejected["last"])}')
            else:
                why = f'no /{self.name}/state within {timeout:g} s'
            raise RuntimeError(f'node {self.name} ({self.executable}) not ready: {why}\n'
                               f'--- {self.log_path} ---\n{self.log()}')
        return msg

    def stop(self, timeout: float = 5.0, sigint_sent: bool = False) -> int | None:
        """SIGINT, then SIGTERM after ``timeout``, then SIGKILL; returns the exit status."""
        if self.proc is None:
            return None
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 2.0),
                          (signal.SIGKILL, 2.0)):
            if self.proc.poll() is not None:
                break
            if not (sig == signal.SIGINT and sigint_sent):
                self.proc.send_signal(sig)
            try:
                self.proc.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        self.returncode = self.proc.poll()
        return self.returncode


def child_pids(pid: int) -> list[int]:
    """
    List the PIDs of the direct children of process ``pid`` (Linux ``/proc``).

    For example an axis node's loop process.
    """
    out = []
    for task in os.listdir(f'/proc/{pid}/task'):
        with open(f'/proc/{pid}/task/{task}/children') as f:
            out += [int(p) for p in f.read().split()]
    return out


class NodeSet:
    """Several :class:`NodeProcess` started together and stopped together (context manager)."""

    def __init__(self, log_dir: str | os.PathLike | None = None,
                 env: Mapping[str, str] | None = None, ready_timeout: float = READY_TIMEOUT):
        self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix='piezoworm_nodes_'))
        self.env = env
        self.ready_timeout = ready_timeout
        self.nodes: list[NodeProcess] = []

    def add(self, executable: str, name: str, parameters: Mapping[str, Any] | None = None,
            params_file: str | os.PathLike | None = None, extra_ros_args: tuple[str, ...] = (),
            ready_when: Callable[[Any], bool] | None = None) -> NodeProcess:
        """Describe one more node (started by :meth:`start`)."""
        node = NodeProcess(executable, name, parameters, params_file, extra_ros_args,
                           env=self.env, log_dir=self.log_dir, ready_when=ready_when)
        self.nodes.append(node)
        return node

    def __getitem__(self, name: str) -> NodeProcess:
        for node in self.nodes:
            if node.name == name:
                return node
        raise KeyError(name)

    def start(self) -> NodeSet:
        """Start every node not started yet, then wait until each one is ready."""
        pending = [n for n in self.nodes if n.proc is None]
        for node in pending:
            node.start()
        for node in pending:
            node.wait_ready(self.ready_timeout)
        return self

    def stop(self, timeout: float = 5.0) -> dict[str, int | None]:
        """Stop every node (the last added first); returns their exit statuses by name."""
        for node in reversed(self.nodes):
            if node.running:
                node.proc.send_signal(signal.SIGINT)
        return {node.name: node.stop(timeout, sigint_sent=True) for node in reversed(self.nodes)}

    def __enter__(self) -> NodeSet:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def stage_node_set(params_file: str | os.PathLike, *, axes: tuple[str, ...] = ('x', 'y'),
                   stage: str = 'stage',
                   axis_parameters: Mapping[str, Mapping[str, Any]] | None = None,
                   stage_parameters: Mapping[str, Any] | None = None,
                   wait_for_holding: bool = True, **node_set_args) -> NodeSet:
    """
    Describe the whole stage: one axis node per axis, then the stage node (not started yet).

    Parameters
    ----------
    params_file : path
        The parameters file of every node (``config/stage.yaml`` or the user's).
    axes, stage : str
        The axis nodes' names, in order, and the stage node's.
    axis_parameters : mapping, optional
        Parameters by axis name, over the file's (an axis not named gets none).
    stage_parameters : mapping, optional
        The stage node's parameters over the file's.
    wait_for_holding : bool
        The stage is ready only once it holds (both axes seen at rest); else at its first
        state.
    **node_set_args
        ``log_dir``, ``env``, ``ready_timeout`` of :class:`NodeSet`.

    Returns
    -------
    NodeSet
        The nodes, to be started with :meth:`NodeSet.start`.

    """
    nodes = NodeSet(**node_set_args)
    for axis in axes:
        nodes.add('axis_node', axis, params_file=params_file,
                  parameters=(axis_parameters or {}).get(axis))
    ready = (lambda m: m.mode == StageState.MODE_HOLDING) if wait_for_holding else None
    nodes.add('stage_node', stage, params_file=params_file, parameters=stage_parameters,
              ready_when=ready)
    return nodes
