"""The bluesky extra costs nothing unused: the rest of the package never imports it."""
import json

import pytest

pytestmark = [pytest.mark.unit, pytest.mark.timeout(120)]


PROBE = """
import json, sys
import {modules}
print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {roots!r}
                        or m.startswith('piezoworm_ros.bluesky'))))
"""


def loaded_after(run_python, *modules):
    roots = ('bluesky', 'ophyd_async', 'event_model')
    run = run_python(PROBE.format(modules=', '.join(modules), roots=roots))
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_the_package_and_its_lab_tools_load_no_bluesky(run_python):
    assert loaded_after(run_python, 'piezoworm_ros', 'piezoworm_ros.lab',
                        'piezoworm_ros.lab.client', 'piezoworm_ros.lab.cli') == []


def test_the_probe_sees_the_extra_when_it_is_imported(run_python):
    # the probe itself can fail: importing the extra shows every one of its modules
    loaded = loaded_after(run_python, 'piezoworm_ros.bluesky')
    assert {m.split('.')[0] for m in loaded} >= {'bluesky', 'ophyd_async', 'event_model'}
    assert 'piezoworm_ros.bluesky.devices' in loaded
