"""docs/parameters.md is what tools/gen_parameters_doc.py writes from the schema now."""
import difflib
import re

from piezoworm_ros.core.parameters import ParamSpec
from piezoworm_ros.nodes import parameters as schema
import pytest
from support.paths import import_tool

pytestmark = pytest.mark.unit

GEN = import_tool('gen_parameters_doc')


def test_the_page_is_what_the_schema_gives_now():
    page = GEN.DOC.read_text() if GEN.DOC.exists() else ''
    want = GEN.render()
    if page != want:
        diff = difflib.unified_diff(page.splitlines(keepends=True),
                                    want.splitlines(keepends=True),
                                    'docs/parameters.md', 'generated')
        pytest.fail('docs/parameters.md is not what the schema gives: run `make docs`\n'
                    + ''.join(list(diff)[:60]))


def test_a_changed_declaration_changes_the_page(monkeypatch):
    before = GEN.render()
    first = GEN.STAGE_SPECS[0]
    monkeypatch.setattr(GEN, 'STAGE_SPECS', [first.replace(default=first.default * 2)]
                        + GEN.STAGE_SPECS[1:])
    assert GEN.render() != before


def test_the_page_lists_every_parameter_of_both_nodes_once_per_node():
    rows = re.findall(r'^\| `([^`]+)` \|', GEN.render(), flags=re.MULTILINE)
    axis = ([s.name for s in schema.AXIS_SPECS] + ['require_homing']
            + [s.name for b in GEN.own_backends()
               for s in schema.backend_specs(b, GEN.load_backend(b))]
            + [s.name for s in schema.model_specs()])
    stage = ([schema.AXES_SPEC.name] + [s.name for s in schema.STAGE_SPECS]
             + [f'<axis>.{s.name}' for s in schema.STAGE_AXIS_SPECS])
    assert rows == axis + stage
    assert {'sim', 'device'} <= set(GEN.own_backends())


@pytest.mark.parametrize('spec, cells', [
    (ParamSpec('a', 0.025, 'x', (-1.0, 1.0), 'm'),
     ['`a`', 'double', '`0.025`', '[-1.0, 1.0]', 'm', 'live', 'x']),
    (ParamSpec('b', 'sim', 'see <backend>.<name> | y', startup_only=True),
     ['`b`', 'string', '`"sim"`', '', '', 'startup only', r'see `<backend>.<name>` \| y']),
    (ParamSpec('c', ['x', 'y'], 'z', read_only=True),
     ['`c`', 'string[]', '`["x", "y"]`', '', '', 'read-only', 'z']),
    (ParamSpec('d', 1e-3, 'w', (1e-300, None), 'kg'),
     ['`d`', 'double', '`0.001`', '>= 1e-300', 'kg', 'live', 'w']),
    (ParamSpec('e', True, 'v'), ['`e`', 'bool', '`true`', '', '', 'live', 'v']),
])
def test_a_row_has_name_type_default_range_unit_access_and_description(spec, cells):
    row = GEN.table([spec]).splitlines()[2]
    assert [c.strip() for c in re.split(r'(?<!\\)\|', row)[1:-1]] == cells
