"""
The stage over the streaming device in real time: installed executables, DDS, the emulator.

x and y with the documented defaults of ``backend: device`` (the device closes the loop, the
axis nodes stream setpoints ``device.stream_lookahead`` ahead) on one two-channel emulator in
``--pace realtime`` (no ``/clock``, no ``use_sim_time``), with the stage node: the stage homes
both axes, then the micrometre circle (every sample, RMS against the core benchmark); the
same circle with 5 % of the datagrams lost and 1 % corrupted both ways; the stream starved
mid-profile; the stage stopped (SIGSTOP) near a profile's end.
"""
import signal
import time

from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.core.planning.paper_profiles import regime_duration
from piezoworm_ros.emulator.process import EmulatorProcess
from piezoworm_ros.lab.client import StageClientError
from piezoworm_ros.lab.launch_free import stage_node_set
import pytest
from support.devices import EMULATOR, START
from support.observers import regime, StageObserver
from support.paths import CONFIG
from support.processes import child_env
from support.streaming import PARAMETERS

pytestmark = [pytest.mark.system, pytest.mark.timeout(600)]

SAMPLE_RATE = 10_000.0


@pytest.fixture(scope='module')
def emulator():
    assert EMULATOR, 'piezoworm_device_emulator is not installed (make setup)'
    emu = EmulatorProcess(['--pace', 'realtime', '--channels', 'x,y',
                           '--initial-position', str(START)], executable=EMULATOR)
    yield emu
    emu.kill()


@pytest.fixture(scope='module')
def nodes(emulator, tmp_path_factory):
    params = dict(PARAMETERS, **{'device.port': emulator.port})
    nodes = stage_node_set(CONFIG, axis_parameters={a: params for a in ('x', 'y')},
                           log_dir=tmp_path_factory.mktemp('stage_streaming_nodes'),
                           env=child_env(), ready_timeout=120.0)
    try:
        nodes.start()
        yield nodes
    finally:
        nodes.stop()


@pytest.fixture(scope='module')
def stage(nodes, emulator):
    client = StageObserver()
    try:
        client.until(lambda: client.stage and all(client.axis[a] for a in 'xy'),
                     what='states at the client')
        try:
            res = client.client.home(timeout=60.0)
        except StageClientError as exc:
            # the device's side (its lateness, overruns, slips) and the axes' own logs
            late = [e for e in emulator.events
                    if e.get('event') in ('overrun', 'clock_slip', 'link_hold', 'underrun')]
            raise AssertionError(f'{exc}; {emulator.describe()}; its lateness events '
                                 f'{late[-10:]}; y log {nodes["y"].log(1500)!r}') from exc
        assert res.success, f'{res.message}; {emulator.describe()}'
        client.until(lambda: all(client.latest(a).homed for a in 'xy'), what='homed')
        yield client
    finally:
        client.close()


def clean_faults(stage):
    """Reset the axes' faults (a test that faulted them) and wait until the stage holds."""
    for axis in 'xy':
        if stage.latest(axis).fault:
            assert stage.reset_fault(axis).success
    stage.until(lambda: not any(stage.latest(a).fault for a in 'xy'), what='faults reset')
    stage.holding()


def test_the_circle_streamed_in_real_time_tracks_every_sample_within_the_benchmark(
        stage, bench, emulator):
    stage.holding()
    res = stage.client.follow(regime('um', stage.here()))
    assert res.status == 'succeeded', res.message
    slips = [e for e in emulator.events if e['event'] in ('clock_slip', 'overrun')]
    assert res.samples == round(regime_duration('um') * SAMPLE_RATE), (res, slips)
    b = bench['um']['rms_error_m']
    print(f'um circle streamed: RMS {res.rms_error * 1e9:.3f} nm, benchmark {b * 1e9:.3f} nm')
    assert res.rms_error == pytest.approx(b, rel=0.02), (res.rms_error, b)
    for axis in 'xy':
        report = emulator.report(axis)
        assert report['underruns'] == 0 and report['late_blocks'] == 0, report


def test_lossy_link_the_circle_succeeds_close_to_clean_or_fails_naming_why(
        stage, bench, emulator):
    clean_faults(stage)
    emulator.command('drop 0.05')
    emulator.command('corrupt 0.01')
    try:
        res = stage.client.follow(regime('um', stage.here()))
        failure = ''
    except StageClientError as exc:
        res, failure = exc.result, str(exc)
    finally:
        emulator.command('drop 0')
        emulator.command('corrupt 0')
    b = bench['um']['rms_error_m']
    if not failure:
        print(f'5 % lost, 1 % corrupted: succeeded, RMS {res.rms_error * 1e9:.3f} nm '
              f'({res.rms_error / b - 1:+.2%} of the benchmark), {res.samples} samples')
        assert res.rms_error == pytest.approx(b, rel=0.02), (res.rms_error, b)
    else:
        print(f'5 % lost, 1 % corrupted: failed: {failure}')
        assert 'axis' in failure and len(failure) > 40, failure
    # never a wrong move: wherever it ended, each axis is where its own device says
    moving = (AxisState.MODE_TRACKING, AxisState.MODE_MOVING)
    stage.until(lambda: all(stage.latest(a).mode not in moving for a in 'xy'),
                what='the axes stopped')
    for axis in 'xy':
        state = stage.latest(axis)
        assert abs(state.position - (emulator.report(axis)['position_m'] - 1e-3)) < 2e-7


def test_a_stream_starved_mid_profile_aborts_the_stage_naming_the_underrun(
        stage, emulator, nodes):
    clean_faults(stage)
    job = stage.client.follow_async(regime('um', stage.here()))
    time.sleep(1.0)
    mark = len(emulator.events)
    if job.done():   # ended before the starving: it says why (job.result raises it)
        job.result(0.0)
        pytest.fail('the profile ended within 1 s')
    emulator.command('starve x 1000')
    with pytest.raises(StageClientError) as failed:
        job.result(30.0)
    assert 'underrun' in str(failed.value), (failed.value, emulator.events[mark:],
                                             nodes['x'].log(3000))
    assert emulator.wait_for('underrun', 2.0, after=mark, channel='x'), emulator.events[mark:]
    print(f'starved x: the stage said: {failed.value}')
    clean_faults(stage)


def test_the_stage_stopped_near_a_profile_end_never_reports_a_false_success(stage, nodes,
                                                                            emulator):
    clean_faults(stage)
    duration = regime_duration('um')
    job = stage.client.follow_async(regime('um', stage.here()))
    time.sleep(max(0.0, duration - 0.5))
    stage_proc = nodes['stage'].proc
    stage_proc.send_signal(signal.SIGSTOP)
    time.sleep(2.0)
    stage_proc.send_signal(signal.SIGCONT)
    try:
        res = job.result(60.0)
        outcome = f'succeeded, RMS {res.rms_error * 1e9:.3f} nm, {res.samples} samples'
        # a success is a verified one: every sample of the profile and the axes arrived
        assert res.samples == round(duration * SAMPLE_RATE), res
        assert res.rms_error < 1e-8, res
    except StageClientError as exc:
        outcome = f'failed: {exc}'
        assert 'axis' in str(exc) or 'stage' in str(exc), exc
    print(f'stage stopped 2 s, 0.5 s before the end: {outcome}')
