"""
docs/interfaces.md's endpoint table against the running nodes, both ways.

The installed x, y and stage executables run as processes (launch-free, ``config/stage.yaml``).
Every row of the table must name endpoints the nodes created, and every endpoint they created
must be in a row, so that the table cannot drift.

Row forms understood: a Name cell with several names (``/<axis>/state``, ``/<axis>/samples``),
``~/name`` resolved per node, ``<axis>`` expanded to the stage's ``axes``. The endpoints every
rclpy node has are left out (the page says which, above the table): :data:`STANDARD_SERVICES`,
:data:`STANDARD_TOPICS`, action internals (``.../_action/...``). The parameters are checked
where they are documented, against the schema that generates docs/parameters.md.
"""
from __future__ import annotations

from dataclasses import dataclass
import re
import time

from piezoworm_ros.ros.context import RosOwner
import pytest
from rclpy._rclpy_pybind11 import NodeNameNonExistentError
from rclpy.action import get_action_server_names_and_types_by_node
from support.paths import REPO_ROOT

pytestmark = pytest.mark.system

DOC = REPO_ROOT / 'docs' / 'interfaces.md'
HEADING = 'Endpoints'  # the section of DOC that holds the table
NODES = ('x', 'y', 'stage')
#: the parameter services every rclpy node offers (and an AsyncParameterClient is a client of)
PARAMETER_SERVICES = ('describe_parameters', 'get_parameter_types', 'get_parameters',
                      'list_parameters', 'set_parameters', 'set_parameters_atomically')
STANDARD_SERVICES = PARAMETER_SERVICES + ('get_type_description',)
STANDARD_TOPICS = ('/rosout', '/parameter_events')
#: the table's "Kind" -> the graph query it is checked against
KINDS = ('publisher', 'subscription', 'service', 'action server', 'parameter client',
         'action client')
#: the services an action client is a client of (``<action>/_action/<service>``)
ACTION_SERVICES = ('send_goal', 'get_result', 'cancel_goal')
GRAPH_SETTLE = 2.0  # s the graph of a node must stay unchanged to count as complete
GRAPH_TIMEOUT = 30.0  # s


# ---------------------------------------------------------------------------- the page's table

@dataclass(frozen=True)
class Row:
    """One table row: its line number in docs/interfaces.md and its cells by column header."""

    line: int
    cells: dict

    def where(self) -> str:
        """Return the row for a failure message: its line and first three cells."""
        return f'docs/interfaces.md line {self.line} ({" | ".join(list(self.cells.values())[:3])})'


def table_after(heading: str) -> list[Row]:
    """Return the rows of the first Markdown table after the ``## heading`` line."""
    lines = DOC.read_text().splitlines()
    try:
        start = lines.index(f'## {heading}')
    except ValueError:
        pytest.fail(f'docs/interfaces.md has no "## {heading}" section')
    header = None
    rows = []
    for number, line in enumerate(lines[start + 1:], start + 2):
        if line.startswith('## '):
            break
        if not line.startswith('|'):
            if header is not None:
                break
            continue
        cells = [c.strip() for c in line.strip().strip('|').split('|')]
        if header is None:
            header = cells
        elif set(line) <= set('|-: '):
            # GitHub renders no table whose delimiter row has another number of cells
            assert len(cells) == len(header), (
                f'docs/interfaces.md line {number}: a delimiter row of {len(cells)} cells under a '
                f'header of {len(header)} ({" | ".join(header)})')
            continue
        else:
            assert len(cells) == len(header), (
                f'docs/interfaces.md line {number}: {len(cells)} cells, the "{heading}" table has '
                f'{len(header)} columns ({" | ".join(header)})')
            rows.append(Row(number, dict(zip(header, cells))))
    assert rows, f'docs/interfaces.md: no table under "## {heading}"'
    return rows


def code_spans(cell: str) -> list[str]:
    """Return the `backticked` items of a cell."""
    return re.findall(r'`([^`]+)`', cell)


def row_nodes(row: Row) -> list[str]:
    """Return the node names of a row's Node cell (``x``, ``y`` (``axis_node``) -> x, y)."""
    names = code_spans(re.sub(r'\(.*?\)', '', row.cells['Node']))
    assert names, f'{row.where()}: no node named in the Node cell'
    for name in names:
        assert name in NODES, f'{row.where()}: unknown node {name!r} (nodes: {NODES})'
    return names


def expand_axes(name: str, axes: list[str]) -> list[str]:
    """``<axis>`` in a name, once per axis of the stage."""
    return [name.replace('<axis>', a) for a in axes] if '<axis>' in name else [name]


def resolve(name: str, node: str) -> str:
    """Resolve a documented name as the graph shows it: ``~/x`` -> ``/<node>/x``."""
    if name.startswith('~/'):
        return f'/{node}/{name[2:]}'
    return name if name.startswith('/') else f'/{name}'


def type_matches(documented: str, actual: str) -> bool:
    """``pkg/Name`` or ``Name`` (the table) against ``pkg/msg/Name`` (graph)."""
    pkg, _, leaf = actual.rpartition('/')
    if '/' in documented:
        return documented == f'{pkg.split("/")[0]}/{leaf}'
    return documented == leaf


# ---------------------------------------------------------------------------- the running nodes

def graph_of(probe, name: str) -> dict:
    """Node ``/name``'s endpoints as the probe sees them now: kind -> {name: types}."""
    return {
        'publisher': dict(probe.get_publisher_names_and_types_by_node(name, '/')),
        'subscription': dict(probe.get_subscriber_names_and_types_by_node(name, '/')),
        'service': dict(probe.get_service_names_and_types_by_node(name, '/')),
        'client': dict(probe.get_client_names_and_types_by_node(name, '/')),
        'action server': dict(get_action_server_names_and_types_by_node(probe, name, '/')),
    }


def settled_graph(probe, name: str) -> dict:
    """Return the node's endpoints once they have stopped changing for ``GRAPH_SETTLE`` s."""
    deadline = time.monotonic() + GRAPH_TIMEOUT
    last, since = None, time.monotonic()
    while time.monotonic() < deadline:
        try:
            graph = graph_of(probe, name)
        except NodeNameNonExistentError:  # not discovered yet
            graph = None
        if graph != last:
            last, since = graph, time.monotonic()
        elif graph and graph['publisher'] and time.monotonic() - since >= GRAPH_SETTLE:
            return graph
        time.sleep(0.2)
    pytest.fail(f'the ROS graph of node /{name} did not settle within {GRAPH_TIMEOUT:g} s')


@pytest.fixture(scope='module')
def running(simulated_stage):
    """Probe the running x, y and stage nodes; name -> the endpoints of each, by kind."""
    graphs = {}
    with RosOwner() as ros:
        probe = ros.create_node('interface_table_probe',
                                start_parameter_services=False, enable_rosout=False)
        for name in NODES:
            graphs[name] = settled_graph(probe, name)
    return graphs


def stage_axes(running) -> list[str]:
    """Return the stage's ``axes`` (what ``<axis>`` stands for), from its node's subscriptions."""
    subs = running['stage']['subscription']
    axes = sorted(n.split('/')[1] for n in subs if n.endswith('/state') and n != '/stage/state')
    assert axes, 'the stage subscribes to no /<axis>/state'
    return axes


def is_standard(kind: str, name: str, node: str) -> bool:
    """Tell whether every rclpy node (or action server) has this endpoint (not in the table)."""
    if '/_action/' in name:
        return True
    if kind in ('publisher', 'subscription'):
        return name in STANDARD_TOPICS
    if kind == 'service':
        return name in {f'/{node}/{s}' for s in STANDARD_SERVICES}
    return False


# ---------------------------------------------------------------------------- the checks

def documented_endpoints(running) -> tuple[dict, list[str]]:
    """(node, kind) -> {resolved name: (row, type or None)} from the endpoint table."""
    axes = stage_axes(running)
    documented: dict = {}
    problems = []
    for row in table_after(HEADING):
        kind = row.cells['Kind']
        names = code_spans(row.cells['Name'])
        if not names:  # a row of notes on the rows above (no endpoint of its own)
            continue
        if kind not in KINDS:
            problems.append(f'{row.where()}: unknown Kind {kind!r} (one of {KINDS})')
            continue
        types = code_spans(row.cells['Type'])
        if types and len(types) not in (1, len(names)):
            problems.append(f'{row.where()}: {len(names)} names but {len(types)} types')
            continue
        for node in row_nodes(row):
            for i, name in enumerate(names):
                typ = (types[0] if len(types) == 1 else types[i]) if types else None
                for one in expand_axes(name, axes):
                    documented.setdefault((node, kind), {})[resolve(one, node)] = (row, typ)
    return documented, problems


def missing_endpoints(documented: dict, running) -> list[str]:
    """Return a line for each documented endpoint that the nodes did not create."""
    problems = []
    for (node, kind), entries in sorted(documented.items()):
        graph = running[node]
        for name, (row, typ) in sorted(entries.items()):
            if kind == 'parameter client':
                target = name.rsplit('/', 1)[0]
                have = {n for n in graph['client'] if n.rsplit('/', 1)[0] == target}
                if name not in have:
                    problems.append(f'{row.where()}: node /{node} has no parameter client of '
                                    f'{name} (its clients: {sorted(graph["client"]) or "none"})')
                continue
            if kind == 'action client':
                missing = [f'{name}/_action/{srv}' for srv in ACTION_SERVICES
                           if f'{name}/_action/{srv}' not in graph['client']]
                if missing:
                    problems.append(f'{row.where()}: node /{node} is no action client of {name} '
                                    f'(no client {", ".join(missing)})')
                continue
            if name not in graph[kind]:
                own = sorted(n for n in graph[kind] if not is_standard(kind, n, node))
                problems.append(f'{row.where()}: node /{node} has no {kind} {name} '
                                f'(its {kind}s, standard ones left out: {own or "none"})')
            elif typ is not None and not any(type_matches(typ, t) for t in graph[kind][name]):
                problems.append(f'{row.where()}: node /{node} {kind} {name} has type '
                                f'{graph[kind][name]}, the table says {typ}')
    return problems


def undocumented_endpoints(documented: dict, running) -> list[str]:
    """Return a line for each endpoint the nodes created that no row of the table names."""
    problems = []
    for node, graph in running.items():
        for kind in ('publisher', 'subscription', 'service', 'action server'):
            listed = documented.get((node, kind), {})
            for name, types in sorted(graph[kind].items()):
                if name not in listed and not is_standard(kind, name, node):
                    problems.append(f'node /{node}: {kind} {name} ({", ".join(types)}) is not '
                                    'in the table')
        # a parameter client of a node is a client of all its parameter services
        targets = {n.rsplit('/', 1)[0] for n in documented.get((node, 'parameter client'), {})}
        actions = set(documented.get((node, 'action client'), {}))
        for name, types in sorted(graph['client'].items()):
            target, _, service = name.rpartition('/')
            action, _, internal = target.rpartition('/')
            if internal == '_action' and action in actions and service in ACTION_SERVICES:
                continue
            if not (target in targets and service in PARAMETER_SERVICES):
                problems.append(f'node /{node}: client {name} ({", ".join(types)}) is not in '
                                'the table')
    return problems


def fail_on(problems: list[str]) -> None:
    """Fail the test with every problem found, one a line."""
    if problems:
        pytest.fail('docs/interfaces.md endpoint table vs the nodes:\n  '
                    + '\n  '.join(problems))


def test_every_documented_endpoint_exists(running):
    documented, problems = documented_endpoints(running)
    fail_on(problems + missing_endpoints(documented, running))


def test_every_endpoint_is_documented(running):
    documented, problems = documented_endpoints(running)
    fail_on(problems + undocumented_endpoints(documented, running))


@pytest.mark.parametrize('kind', ['publisher', 'subscription', 'service', 'action server',
                                  'action client', 'parameter client'])
def test_an_endpoint_left_out_of_the_table_is_named(running, kind):
    """Each kind of row, taken out of the table, leaves its endpoints reported undocumented."""
    documented, _ = documented_endpoints(running)
    keys = sorted(k for k in documented if k[1] == kind)
    assert keys, f'the table has no {kind} row'
    node, _ = keys[0]
    name = sorted(documented[keys[0]])[0]
    del documented[keys[0]][name]
    problems = undocumented_endpoints(documented, running)
    shown = name.rsplit('/', 1)[0] if kind == 'parameter client' else name
    assert any(f'node /{node}:' in p and shown in p for p in problems), (
        f'{kind} {name} of /{node} left out, but no problem names it: {problems}')
