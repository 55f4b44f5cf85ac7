"""
The stage over the emulated device: installed executables, DDS, the emulator as a process.

x and y (``backend: device``) on one two-channel emulator in lockstep that is the ROS clock
(``--clock``; every node on ``use_sim_time``), with the stage node: the stage homes both
axes, then its 1 mm move, the micrometre circle (every sample, RMS against the core
benchmark) and the bad-input checks of the simulated-stage tests (the same check).

In lockstep the Python hosts run the device slower than real time; on the device's clock
that is invisible to the nodes, so the criteria are the simulated stage's.
"""
from piezoworm_ros.core.planning.paper_profiles import regime_duration
from piezoworm_ros.emulator.process import EmulatorProcess
from piezoworm_ros.lab.client import StageClient
from piezoworm_ros.lab.launch_free import stage_node_set
import pytest
from support import devices
from support.devices import EMULATOR, START
from support.observers import check_every_bad_input_is_refused, regime, StageObserver, WAIT
from support.paths import CONFIG
from support.processes import assert_exited_cleanly, child_env

pytestmark = [pytest.mark.system, pytest.mark.timeout(600)]

SAMPLE_RATE = 10_000.0
#: wall-clock time per second of device time the waits allow: two Python hosts keep the
#: lockstep device at about 3.5 kHz here (0.35 of real time), slower on a loaded machine
SLOWDOWN = 5.0


class DeviceClient(StageObserver):
    """
    The simulated-stage tests' observer and client, their bounded waits stretched to device time.

    Their bounds count the stage's periods (one /diagnostics a second, for one), and on the
    device's clock a second lasts about three of the wall clock's.
    """

    def __init__(self):
        super().__init__(timeout=WAIT * SLOWDOWN, use_sim_time=True)

    def until(self, predicate, timeout=WAIT, what='condition'):
        return super().until(predicate, timeout * SLOWDOWN, what)

    def wait(self, future, timeout=WAIT):
        return super().wait(future, timeout * SLOWDOWN)


def axis_parameters(port):
    """Return the homing test's device axis parameters, on the device's clock."""
    return dict(devices.axis_parameters(port), use_sim_time=True)


@pytest.fixture(scope='module')
def emulator():
    assert EMULATOR, 'piezoworm_device_emulator is not installed (make setup)'
    emu = EmulatorProcess(['--pace', 'lockstep', '--channels', 'x,y', '--clock',
                           '--initial-position', str(START)], executable=EMULATOR)
    yield emu
    emu.kill()


@pytest.fixture(scope='module')
def stage(emulator, tmp_path_factory):
    nodes = stage_node_set(CONFIG, axis_parameters={a: axis_parameters(emulator.port)
                                                    for a in ('x', 'y')},
                           stage_parameters={'use_sim_time': True},
                           log_dir=tmp_path_factory.mktemp('stage_device_nodes'), env=child_env(),
                           ready_timeout=120.0)
    client = None
    try:
        nodes.start()
        with StageClient(stage='stage', timeout=30.0) as facade:
            res = facade.home(timeout=120.0)
            assert res.success, f'{res.message}; {emulator.describe()}'
        client = DeviceClient()
        client.until(lambda: client.stage and all(client.axis[a] for a in 'xy'),
                     what='states at the client')
        client.until(lambda: all(client.latest(a).homed for a in 'xy'), what='homed')
        client.client.wait_ready(WAIT * SLOWDOWN)   # the actions and ~/stop, found once
        yield client
    finally:
        if client is not None:
            client.close()
        statuses = nodes.stop()
    assert_exited_cleanly(nodes, statuses)


def test_every_bad_input_is_refused_with_a_message_and_nothing_moves(stage):
    check_every_bad_input_is_refused(stage)


def test_the_stage_homed_both_axes_at_the_index_mark(stage, emulator):
    # zero = the index mark (1 mm on the device's scale); the search stopped past it, at
    # 1 mm/s and 0.05 m/s^2 (config/stage.yaml) v^2 / 2a = 10 um plus the detection
    overshoot = 1e-3 ** 2 / (2 * 0.05)
    for axis in 'xy':
        position = stage.latest(axis).position
        assert overshoot <= position < 2 * overshoot, stage.latest(axis)
        assert emulator.report(axis)['position_m'] - 1e-3 == pytest.approx(position, abs=2e-7)


def test_one_millimetre_move_arrives(stage, emulator):
    stage.holding()
    x0, y0 = stage.here()
    target = (x0 + 1e-3, y0 + 0.5e-3)
    res = stage.client.move_to(*target)      # raises unless it succeeded
    assert res.status == 'succeeded', res.message
    assert (res.final_x, res.final_y) == pytest.approx(target, abs=1e-7)
    assert res.final_error <= 1e-7
    # the device's own count agrees (its frame is 1 mm off: the zero is at the mark)
    assert emulator.report('x')['position_m'] - 1e-3 == pytest.approx(target[0], abs=2e-7)
    assert emulator.report('y')['position_m'] - 1e-3 == pytest.approx(target[1], abs=2e-7)


def test_circle_over_the_device_tracks_every_sample_within_the_core_benchmark(stage, bench):
    stage.holding()
    res = stage.client.follow(regime('um', stage.here()))
    assert res.status == 'succeeded', res.message
    assert res.samples == round(regime_duration('um') * SAMPLE_RATE)
    b = bench['um']['rms_error_m']
    assert res.rms_error == pytest.approx(b, rel=0.02), (res.rms_error, b)
