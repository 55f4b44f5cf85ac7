"""The ROS domains the suite's processes take (test/support/domains.py)."""
import pytest
from support.domains import (EPHEMERAL_PORT_START, MAX_DOMAIN, MAX_WORKERS, run_domain_id,
                             unicast_port)

pytestmark = pytest.mark.unit


def test_the_highest_domain_is_the_ros_docs_and_its_ports_are_below_the_ephemeral_range():
    assert MAX_DOMAIN == 101       # "choose a domain ID between 0 and 101" (ROS 2 docs)
    assert unicast_port(MAX_DOMAIN) + 1 < EPHEMERAL_PORT_START <= unicast_port(MAX_DOMAIN + 1)


@pytest.mark.parametrize('worker', ['', 'gw0', f'gw{MAX_WORKERS - 1}'])
def test_every_pid_gives_a_domain_below_the_ephemeral_ports(worker):
    domains = {run_domain_id(pid, None, worker) for pid in range(1000)}
    assert min(domains) >= 1 and max(domains) <= MAX_DOMAIN


def test_each_worker_has_a_domain_of_its_own_above_the_runs():
    run = run_domain_id(4242)
    workers = [run_domain_id(999, str(run), f'gw{k}') for k in range(MAX_WORKERS)]
    assert workers == list(range(run + 1, run + 1 + MAX_WORKERS))


@pytest.mark.parametrize('base, worker', [(str(MAX_DOMAIN), 'gw0'), ('-3', '')])
def test_a_domain_outside_the_safe_range_is_refused_with_the_reason(base, worker):
    with pytest.raises(ValueError, match='ephemeral'):
        run_domain_id(1, base, worker)
