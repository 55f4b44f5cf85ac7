"""
Child processes of the tests: their environment, the axis node started as a user would, stops.

ROS-free, so ``conftest.py`` (and the unit tier) can import it.
"""
import os
import signal
import subprocess
import time

from support.paths import installed_executable

#: the installed axis node
AXIS_NODE = installed_executable('axis_node')
#: s for a fresh axis node's first state: numba compiles the kernels on the first run
READY_TIMEOUT = 60.0


def child_env(extra=None):
    """Return the environment for child processes: this one, plus ``extra``."""
    env = dict(os.environ)
    env.update(extra or {})
    return env


def start_node(name='x', *params, params_file=None):
    """Start the installed axis node as ``name`` with ``-p`` ``params``; output on stdout."""
    cmd = [str(AXIS_NODE), '--ros-args', '-r', f'__node:={name}']
    if params_file is not None:
        cmd += ['--params-file', str(params_file)]
    for p in params:
        cmd += ['-p', p]
    return subprocess.Popen(cmd, env=child_env({'PYTHONUNBUFFERED': '1'}),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _end(proc, sig, timeout, after_kill):
    """
    Send ``sig`` to ``proc`` if it runs; its (stdout, stderr) once it has exited.

    SIGKILL if it has not within ``timeout`` s, then ``after_kill`` s more for the output.
    """
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
    return proc.communicate(timeout=after_kill)


def stop_process(proc, sig=signal.SIGINT, timeout=5.0):
    """Send ``sig`` (SIGKILL after ``timeout`` s); return (seconds to exit, output)."""
    t0 = time.monotonic()
    out, _ = _end(proc, sig, timeout, 5.0)
    return time.monotonic() - t0, out


def kill(proc, timeout=5.0):
    """Terminate ``proc`` (SIGINT, then SIGKILL); return (stdout, stderr), empty if unreadable."""
    try:
        return _end(proc, signal.SIGINT, timeout, timeout)
    except (subprocess.TimeoutExpired, ValueError):
        return '', ''


def describe_threads(pid):
    """
    Describe each thread of process ``pid`` from ``/proc``, for a failure message.

    Per thread: its id, name, state, kernel wait channel and blocked and pending signals
    (hex masks); first the signals pending for the whole process and those it catches.
    """
    def field(text, key):
        return text.split(key + ':', 1)[1].split('\n', 1)[0].strip() if key + ':' in text else '?'

    def read(path):
        try:
            with open(path) as f:
                return f.read()
        except OSError:
            return ''

    status = read(f'/proc/{pid}/status')
    lines = [f'process {pid}: pending {field(status, "ShdPnd")}, caught {field(status, "SigCgt")}']
    try:
        tids = sorted(os.listdir(f'/proc/{pid}/task'), key=int)
    except OSError:
        return f'process {pid}: gone'
    for tid in tids:
        task = f'/proc/{pid}/task/{tid}'
        st = read(f'{task}/status')
        lines.append(f'  {tid} {read(f"{task}/comm").strip()!r} {field(st, "State")} '
                     f'wchan {read(f"{task}/wchan").strip() or "-"} blocked {field(st, "SigBlk")} '
                     f'pending {field(st, "SigPnd")}')
    return '\n'.join(lines)


def pause_process(pid, seconds):
    """Stop process ``pid`` (SIGSTOP) for ``seconds`` s; SIGCONT even if interrupted."""
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def assert_exited_cleanly(nodes, statuses):
    """Assert that every node of ``nodes`` (a NodeSet) stopped with status 0 (log if not)."""
    for name, status in statuses.items():
        assert status == 0, f'{name} exited with {status}:\n{nodes[name].log()}'
