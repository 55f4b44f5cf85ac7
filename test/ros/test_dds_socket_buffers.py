"""
The package's DDS profile gives every participant's UDP sockets room for a reader off the CPU.

A child process creates a node under the tests' DDS environment (the package's loopback
profile) and reports the receive and send buffers of its own UDP sockets (``SO_RCVBUF``,
``SO_SNDBUF`` of the file descriptors it holds). With the kernel's default 208 KiB, a reader
kept off the CPU for tens of ms overflowed and lost datagrams (docs/network.md).
"""
import json
import os
import xml.etree.ElementTree as ET

from piezoworm_ros.ros.network import loopback_profile
import pytest
from support.domains import EPHEMERAL_PORT_START, unicast_port
from support.paths import FASTDDS_PROFILE_NS as NS

pytestmark = pytest.mark.node


CHILD = r"""
import json, os, socket, stat
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node('socket_buffers_probe')
node.create_subscription(String, 'probe', lambda m: None, 10)
buffers = []
for name in os.listdir('/proc/self/fd'):
    fd = int(name)
    try:
        if not stat.S_ISSOCK(os.fstat(fd).st_mode):
            continue
        s = socket.socket(fileno=os.dup(fd))
    except OSError:
        continue
    with s:
        if s.type == socket.SOCK_DGRAM and s.family == socket.AF_INET:
            buffers.append([s.getsockname()[1],
                            s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF),
                            s.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF)])
node.destroy_node()
rclpy.shutdown()
print(json.dumps(buffers))
"""


def _kernel_max(name: str) -> int:
    with open(f'/proc/sys/net/core/{name}') as f:
        return int(f.read())


def _wanted(element: str, kernel_max: str) -> int:
    """Return what a socket reports for the profile's ``element`` (Linux doubles it, capped)."""
    found = ET.parse(loopback_profile()).find(f'.//f:{element}', NS)
    assert found is not None, f'the profile asks for no {element}: the kernel default then'
    asked = int(found.text)
    return 2 * min(asked, _kernel_max(kernel_max))


def test_every_dds_udp_socket_has_the_profiles_buffers(run_python):
    done = run_python(CHILD, timeout=60.0)
    assert done.returncode == 0, done.stderr[-2000:]
    # sockets never bound (port 0) carry no DDS traffic: only the bound ones count
    bound = [b for b in json.loads(done.stdout.strip().splitlines()[-1]) if b[0] != 0]
    want_receive = _wanted('receiveBufferSize', 'rmem_max')
    want_send = _wanted('sendBufferSize', 'wmem_max')
    # more than the kernel's default (208 KiB, reported doubled)
    assert min(want_receive, want_send) > 2 * 212992, (want_receive, want_send)
    # the participant's unicast receivers, metatraffic and user data: the RTPS well-known
    # ports of the domain (participant ids 0-31)
    domain = int(os.environ['ROS_DOMAIN_ID'])
    receivers = [b for b in bound if unicast_port(domain) <= b[0] < unicast_port(domain, 32)]
    assert len(receivers) >= 2, bound
    assert all(rb >= want_receive for _, rb, _ in receivers), (want_receive, bound)
    # and the one it sends from: an ephemeral port, its send buffer the profile's
    assert any(sb >= want_send for port, _, sb in bound if port >= EPHEMERAL_PORT_START), \
        (want_send, bound)
