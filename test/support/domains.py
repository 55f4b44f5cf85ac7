"""The ROS domain of a test run and of each of its pytest-xdist workers (test/conftest.py)."""

#: The RTPS well-known ports (Fast DDS's defaults): participant ``p`` of a domain receives
#: unicast metatraffic on PORT_BASE + DOMAIN_GAIN * domain + UNICAST_OFFSET + 2 p, user data
#: one port above
PORT_BASE, DOMAIN_GAIN, UNICAST_OFFSET = 7400, 250, 10
#: The first port of Linux's ephemeral range (net.ipv4.ip_local_port_range's default)
EPHEMERAL_PORT_START = 32768
#: The highest domain whose first participant's ports stay below the ephemeral range: above
#: it a port the kernel hands to any socket can be the one a participant needs (101, the ROS
#: 2 docs' limit for Linux, "The ROS_DOMAIN_ID")
MAX_DOMAIN = (EPHEMERAL_PORT_START - PORT_BASE - UNICAST_OFFSET) // DOMAIN_GAIN
#: xdist workers a run's domains leave room for (each worker one domain above the run's)
MAX_WORKERS = 8


def run_domain_id(pid: int, base: str | None = None, worker: str = '') -> int:
    """
    Return the domain of a test process: the run's (``base``, or from ``pid``) +1 per worker.

    Workers inherit the controller's domain (``base``); each moves to its own, so the nodes
    of parallel modules (fixed names: x, y, stage) never meet. ``worker`` is
    ``PYTEST_XDIST_WORKER`` ('gw0', 'gw1', ...; '' for no worker).

    Raises
    ------
    ValueError
        If the domain would be outside 0..MAX_DOMAIN.

    """
    domain = int(base) if base else pid % (MAX_DOMAIN - MAX_WORKERS) + 1   # 1..93
    if worker.startswith('gw'):
        domain += 1 + int(worker[2:])
    if not 0 <= domain <= MAX_DOMAIN:
        raise ValueError(f'test domain id {domain} is outside 0..{MAX_DOMAIN} (above it '
                         f'DDS ports fall in the ephemeral port range)')
    return domain


def unicast_port(domain: int, participant: int = 0) -> int:
    """Return the port participant ``participant`` of ``domain`` receives metatraffic on."""
    return PORT_BASE + DOMAIN_GAIN * domain + UNICAST_OFFSET + 2 * participant
