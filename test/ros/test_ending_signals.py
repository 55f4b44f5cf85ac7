"""
Only the main thread takes SIGINT and SIGTERM: every other thread of a lab script blocks them.

A signal that Linux gives to another thread sets Python's flag but does not wake the main
thread from a sleep or a blocking read: a script would end only after it. A fresh process
imports the package first (as a script does), makes a recorder and a client, and reads each
thread's blocked signals from /proc; then SIGTERM ends it at once, mid-sleep.
"""
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.node

SCRIPT = """
import os, signal, sys, threading, time
from piezoworm_ros.lab.client import StageClient
from piezoworm_ros.lab.recording import BagRecorder
rec = BagRecorder(sys.argv[1], topics=['/stage/state'])
client = StageClient(timeout=5.0)
time.sleep(0.5)   # the spin threads' first rounds: whatever they start is started
ending = (1 << (signal.SIGINT - 1)) | (1 << (signal.SIGTERM - 1))
main = threading.main_thread().native_id
for tid in os.listdir('/proc/self/task'):
    with open(f'/proc/self/task/{tid}/status') as f:
        status = dict(line.split(':', 1) for line in f.read().splitlines() if ':' in line)
    deaf = int(status['SigBlk'], 16) & ending == ending
    print(tid, 'main' if int(tid) == main else 'other', status['Name'].strip(), deaf)
print('ready', flush=True)
time.sleep(60.0)
"""


def test_every_thread_but_the_main_one_blocks_sigint_and_sigterm(tmp_path):
    proc = subprocess.Popen([sys.executable, '-u', '-c', SCRIPT, str(tmp_path / 'bag')],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        for line in proc.stdout:
            if line.strip() == 'ready':
                break
            lines.append(line.split())
        assert lines, proc.stderr.read()
        others = [t for t in lines if t[1] == 'other']
        assert len(others) >= 10, lines       # rclpy's, Fast DDS's, numpy's, the package's
        assert [t for t in others if t[-1] != 'True'] == []
        assert [t[-1] for t in lines if t[1] == 'main'] == ['False']
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20.0) == 128 + signal.SIGTERM, proc.stderr.read()
        assert time.monotonic() - sent < 10.0
    finally:
        proc.kill()
        proc.wait()
