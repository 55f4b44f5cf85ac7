"""
The running nodes declare exactly the schema's parameters, with its descriptors.

The installed x, y and stage executables run as processes (launch-free, ``config/stage.yaml``).
Each node's declared parameters must be the schema's (``piezoworm_ros/nodes/parameters.py``,
from which docs/parameters.md is generated) plus rclpy's own, each with the descriptor the
schema gives, and hold the parameter file's value, or the default where it sets none.
"""
from __future__ import annotations

from piezoworm_ros.core.backends.base import backend_names, load_backend
from piezoworm_ros.nodes.parameters import AXES_SPEC, axis_schema, backend_specs, stage_schema
from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.parameter_schema import descriptor
import pytest
from rclpy.parameter import parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from support.paths import CONFIG
from support.waiting import wait_future
import yaml

pytestmark = pytest.mark.system

NODES = ('x', 'y', 'stage')
#: the parameters every rclpy node declares (not the schema's)
STANDARD_PARAMETERS = ('use_sim_time', 'start_type_description_service')
#: the descriptor fields compared with the schema's
FIELDS = ('type', 'description', 'read_only', 'additional_constraints')


def declared(node, name: str) -> dict:
    """Every parameter node ``name`` declared: name -> (descriptor, value)."""
    client = AsyncParameterClient(node, name)  # its clients go with the probe node
    assert client.wait_for_services(10.0), f'/{name}: no parameter services'
    names = list(wait_future(client.list_parameters([], 0),
                             what=f'/{name}/list_parameters').result.names)
    described = wait_future(client.describe_parameters(names),
                            what=f'/{name}/describe_parameters').descriptors
    values = wait_future(client.get_parameters(names), what=f'/{name}/get_parameters').values
    return {d.name: (d, parameter_value_to_python(v)) for d, v in zip(described, values)}


@pytest.fixture(scope='module')
def running(simulated_stage):
    """Probe the running x, y and stage nodes; name -> what each declared."""
    found = {}
    with RosOwner() as ros:
        probe = ros.create_node('parameter_schema_probe',
                                start_parameter_services=False, enable_rosout=False)
        ros.spin(probe, events=False)
        for name in NODES:
            found[name] = declared(probe, name)
    return found


def _flat(section: dict, prefix: str = '') -> dict:
    """Return a parameter file's node section as dotted names."""
    out = {}
    for key, value in section.items():
        if isinstance(value, dict):
            out.update(_flat(value, f'{prefix}{key}.'))
        else:
            out[f'{prefix}{key}'] = value
    return out


def file_values(node: str) -> dict:
    """Return what config/stage.yaml sets for ``node`` (its section over ``/**``)."""
    config = yaml.safe_load(CONFIG.read_text())
    values = _flat(config['/**']['ros__parameters'])
    values.update(_flat(config[node]['ros__parameters']))
    return values


def expected_specs(node: str, values: dict) -> dict:
    """Return the schema's specs of ``node`` as configured by ``values``."""
    if node == 'stage':
        specs = stage_schema(list(values.get('axes', AXES_SPEC.default))).specs
        return dict(specs, axes=AXES_SPEC)
    backend = values.get('backend', 'sim')
    return axis_schema(backend, load_backend(backend)).specs


@pytest.mark.parametrize('node', NODES)
def test_a_node_declares_exactly_the_schema_with_its_descriptors(running, node):
    values = file_values(node)
    specs = expected_specs(node, values)
    have = running[node]
    assert set(have) - set(STANDARD_PARAMETERS) == set(specs), (
        f'/{node}: declared but not in the schema: '
        f'{sorted(set(have) - set(specs) - set(STANDARD_PARAMETERS))}; in the schema but not '
        f'declared: {sorted(set(specs) - set(have))}')
    problems = []
    for name, spec in sorted(specs.items()):
        got, want = have[name][0], descriptor(spec)
        for field in FIELDS:
            if getattr(got, field) != getattr(want, field):
                problems.append(f'{name}.{field}: {getattr(got, field)!r}, the schema gives '
                                f'{getattr(want, field)!r}')
        ranges = [(r.from_value, r.to_value) for r in
                  list(got.floating_point_range) + list(got.integer_range)]
        want_ranges = [(r.from_value, r.to_value) for r in
                       list(want.floating_point_range) + list(want.integer_range)]
        if ranges != want_ranges:
            problems.append(f'{name}: range {ranges}, the schema gives {want_ranges}')
    assert not problems, f'/{node} against the schema:\n  ' + '\n  '.join(problems)


def other_backends(node: str, values: dict) -> dict:
    """Return the settings of the backends ``node`` does not run, by name (none for the stage)."""
    if node == 'stage':
        return {}
    return {spec.name: spec for name in backend_names() if name != values.get('backend', 'sim')
            for spec in backend_specs(name, load_backend(name))}


@pytest.mark.parametrize('node', NODES)
def test_a_node_holds_the_parameter_files_values_and_else_the_defaults(running, node):
    values = file_values(node)
    specs = expected_specs(node, values)
    # another backend's settings are declared only with that backend: valid ones are kept
    others = other_backends(node, values)
    unknown = set(values) - set(STANDARD_PARAMETERS) - set(specs) - set(others)
    assert not unknown, f'config/stage.yaml sets for /{node} what no schema has: {unknown}'
    bad = [others[n].check(values[n]) for n in set(values) & set(others)]
    assert not any(bad), bad
    wrong = {name: (running[node][name][1], values.get(name, spec.default))
             for name, spec in specs.items()
             if running[node][name][1] != values.get(name, spec.default)}
    assert not wrong, f'/{node}: (running, expected) {wrong}'
