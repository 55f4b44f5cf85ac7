"""
DDS stays on loopback and off shared memory: the nodes in a network namespace of the test's own.

Each test runs a child in a fresh network namespace (``unshare --net --map-root-user``) that
has loopback and one veth interface ``d0`` with an address, the default route and the
multicast route ``224.0.0.0/4``: a datagram sent anywhere but 127.0.0.1 (a multicast
announcement, a unicast to another address) leaves on ``d0`` and counts in its transmit
counters (``/proc/net/dev`` of the namespace). The namespace also keeps the domain to the
test: no participant of another run shares it.

- x, y and the stage (launch-free, simulated) start, are ready (states received, the stage
  holds) and run a move: not one packet leaves on ``d0``, and no process of theirs (nodes,
  loop processes, the client) maps a Fast DDS shared-memory file. A control without the
  profile (Fast DDS's defaults, ``SUBNET``) shows that the counter sees a leak.
- Sixteen participants in four processes (more than the suite or a lab puts on one domain)
  all discover each other: the profile's ``maxInitialPeersRange`` covers them (with Fast
  DDS's default of 4, those above the fourth never meet).
"""
import json
import os
import shutil
import subprocess
import sys

from piezoworm_ros.ros.network import PROFILE_VARIABLE, RANGE_VARIABLE
import pytest
from support.paths import CONFIG, REPO_ROOT
from support.processes import child_env

pytestmark = [pytest.mark.system, pytest.mark.timeout(120)]

#: the namespace: loopback, and d0 where whatever is not for 127.0.0.1 goes
NETNS_SETUP = (
    'ip link set lo up',
    'ip link add d0 type veth peer name d0peer',
    # no IPv6 on either end: the kernel's own neighbour and router solicitations
    'sysctl -q -w net.ipv6.conf.d0.disable_ipv6=1 net.ipv6.conf.d0peer.disable_ipv6=1',
    'ip addr add 10.254.0.1/24 dev d0',
    'ip link set d0peer up',
    'ip link set d0 up',
    'ip route add default dev d0',
    'ip route add 224.0.0.0/4 dev d0',
)

#: run in the namespace before the test's own code: the setup, and the d0 counter
PRELUDE = f"""
import json, os, re, subprocess, sys, time
for command in {NETNS_SETUP!r}:
    subprocess.run(command.split(), check=True)


def d0_tx_packets():
    for line in open('/proc/net/dev'):
        name, _, counters = line.partition(':')
        if name.strip() == 'd0':
            return int(counters.split()[9])
    raise RuntimeError('no d0 in /proc/net/dev')


FAST_DDS_SHM = re.compile(r'/dev/shm/(fastrtps_|fast_datasharing|sem\\.fastrtps)')


def fast_dds_shm(pid):
    # the Fast DDS shared-memory files process pid maps or holds open
    found = set()
    for line in open(f'/proc/{{pid}}/maps'):
        if FAST_DDS_SHM.search(line):
            found.add(line.split()[-1])
    for fd in os.listdir(f'/proc/{{pid}}/fd'):
        try:
            target = os.readlink(f'/proc/{{pid}}/fd/{{fd}}')
        except OSError:
            continue
        if FAST_DDS_SHM.search(target):
            found.add(target)
    return sorted(found)
"""

NODES = PRELUDE + """
from piezoworm_ros.lab.client import StageClient
from piezoworm_ros.lab.launch_free import child_pids, stage_node_set

config, log_dir = sys.argv[1:3]
out = {'tx_before': d0_tx_packets()}
nodes = stage_node_set(config, log_dir=log_dir)
try:
    nodes.start()   # each node's first state received, the stage holding
    client = StageClient(timeout=30.0)
    try:
        start = client.wait_ready(30.0)
        x, y = start.axes['x'].setpoint, start.axes['y'].setpoint
        out['move'] = client.move_to(x + 2e-6, y - 2e-6).success
        out['states'] = sorted(client.state().axes)
        pids = {n.name: n.proc.pid for n in nodes.nodes}
        pids.update({f'{name} loop': child for name, pid in list(pids.items())
                     for child in child_pids(pid)})
        pids['client'] = os.getpid()
        out['scanned'] = sorted(pids)
        out['shm'] = {name: fast_dds_shm(pid) for name, pid in pids.items()
                      if fast_dds_shm(pid)}
    finally:
        client.close()
    out['tx_after'] = d0_tx_packets()
finally:
    out['statuses'] = nodes.stop()
    out['logs'] = {n.name: n.log() for n in nodes.nodes}
# the control: Fast DDS's defaults, which announce on every interface
env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET')
env.pop('FASTRTPS_DEFAULT_PROFILES_FILE')
before = d0_tx_packets()
subprocess.run([sys.executable, '-c', (
    'import time, rclpy; rclpy.init(); n = rclpy.create_node("leak_control"); '
    'time.sleep(1.0); n.destroy_node(); rclpy.shutdown()')], env=env, check=True, timeout=60)
out['control_tx'] = d0_tx_packets() - before
print(json.dumps(out))
"""

#: one process of the crowd: ``count`` participants, each waiting to see ``total`` nodes
PARTICIPANTS = """
import sys, time
import rclpy
from rclpy.context import Context
count, total, timeout = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
nodes = []
for i in range(count):
    context = Context()
    rclpy.init(context=context)
    nodes.append(rclpy.create_node(f'crowd_{sys.argv[4]}_{i}', context=context))
deadline = time.monotonic() + timeout
while True:
    seen = [sum(name.startswith('crowd_') for name in node.get_node_names()) for node in nodes]
    if min(seen) >= total or time.monotonic() > deadline:
        break
    time.sleep(0.1)
print(min(seen), round(time.monotonic() - deadline + timeout, 2), flush=True)
sys.stdin.read()   # every process stays until the last one has counted
for node in nodes:
    context = node.context
    node.destroy_node()
    rclpy.shutdown(context=context)
"""

CROWD = PRELUDE + """
processes, per_process, timeout = 4, 4, 40.0
total = processes * per_process
children = [subprocess.Popen([sys.executable, '-c', sys.argv[1], str(per_process), str(total),
                              str(timeout), str(i)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
            for i in range(processes)]
counts = [child.stdout.readline().split() for child in children]
for child in children:
    child.communicate('', timeout=30)
print(json.dumps({'total': total, 'seen': [int(c[0]) for c in counts],
                  'seconds': [float(c[1]) for c in counts], 'tx': d0_tx_packets()}))
"""


def run_in_netns(code, *args, timeout=100.0):
    """Run Python ``code`` in a network namespace of its own; the JSON it printed last."""
    unshare = shutil.which('unshare')
    assert unshare, 'unshare (util-linux) is needed to prove that DDS stays on loopback'
    run = subprocess.run([unshare, '--net', '--map-root-user', sys.executable, '-c', code,
                          *map(str, args)], cwd=str(REPO_ROOT), env=child_env(),
                         capture_output=True, text=True, timeout=timeout)
    assert run.returncode == 0, f'namespace child failed:\n{run.stdout}\n{run.stderr}'
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_the_tests_run_on_the_packages_loopback_profile():
    assert os.environ[PROFILE_VARIABLE].endswith('fastdds_loopback.xml')
    assert os.environ[RANGE_VARIABLE] == 'SYSTEM_DEFAULT'


@pytest.fixture(scope='module')
def stage_in_netns(tmp_path_factory):
    return run_in_netns(NODES, CONFIG, tmp_path_factory.mktemp('netns_nodes'))


def test_nodes_at_work_send_nothing_off_loopback(stage_in_netns):
    out = stage_in_netns
    logs = '\n'.join(f'--- {name}\n{log}' for name, log in out['logs'].items())
    assert out['move'] is True, logs
    assert out['states'] == ['x', 'y']
    assert out['statuses'] == {'x': 0, 'y': 0, 'stage': 0}, logs
    assert out['tx_after'] - out['tx_before'] == 0, 'datagrams left on d0, not loopback'
    # the counter sees a leak when there is one: Fast DDS's defaults announce on d0
    assert out['control_tx'] > 0


def test_no_node_maps_fast_dds_shared_memory(stage_in_netns):
    out = stage_in_netns
    assert {'x', 'y', 'stage', 'x loop', 'y loop', 'client'} <= set(out['scanned'])
    assert out['shm'] == {}, 'Fast DDS shared memory in use (a SHM transport or data sharing)'


def test_sixteen_participants_on_one_domain_all_meet():
    out = run_in_netns(CROWD, PARTICIPANTS)
    assert out['seen'] == [out['total']] * 4, out
    assert out['tx'] == 0
