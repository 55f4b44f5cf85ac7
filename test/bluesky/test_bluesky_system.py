"""
piezoworm_ros.bluesky under the RunEngine against the installed x, y and stage nodes.

One node set for the module (launch-free, simulated backends), one RunEngine, the stage's
devices on one StageLink, and a separate StageClient that watches /x/state and /y/state on
its own. The documents of each run are collected by a RunEngine subscriber and checked: the
step scans' readbacks against the requested points and the watcher, the detector against
its formula, the fly scan's samples against the stage's FollowProfile result.
"""
import math
import threading

from bluesky import RunEngine
import bluesky.plan_stubs as bps
import bluesky.plans as bp
from bluesky.run_engine import call_in_bluesky_event_loop
from bluesky.utils import FailedStatus, RunEngineInterrupted
import numpy as np
from numpy.testing import assert_allclose
from piezoworm_interfaces.msg import AxisState, StageState
from piezoworm_ros.bluesky import (fly_profile, ProfileFlyer, spot_intensity, SpotDetector,
                                   Stage, StageLink)
from piezoworm_ros.core.planning.paper_profiles import regime_profile
from piezoworm_ros.lab.client import StageClient, StageClientError
from piezoworm_ros.lab.launch_free import stage_node_set
import pytest
from support.paths import CONFIG
from support.processes import assert_exited_cleanly
from support.waiting import wait_until

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]

SPOT_WIDTH = 40e-6   # m
READBACK_TOLERANCE = 100e-9   # m: how far a step scan's readback may be from its point
SAMPLE_RATE = 10000.0   # Hz, the axes' control rate (config/stage.yaml)


class Lab:
    """What the tests share: the RunEngine, the devices, the watcher, the documents."""

    def __init__(self, client, watcher):
        self.link = StageLink(client)
        self.watcher = watcher
        self.RE = RunEngine({}, call_returns_result=True)
        self.stage = Stage(self.link, name='stage')
        self.flyer = ProfileFlyer(self.link, name='flyer')
        for device in (self.stage, self.flyer):
            call_in_bluesky_event_loop(device.connect(timeout=60.0))
        self.docs = []
        self.watched = []   # (event seq_num, watcher's x and y states at the event)
        self.RE.subscribe(self._on_document)

    def _on_document(self, name, doc):
        self.docs.append((name, doc))
        if name == 'event':
            snap = self.watcher.state(0.0)
            self.watched.append((doc['seq_num'], snap.axes['x'], snap.axes['y']))

    def spot(self, x0, y0):
        """Return a connected SpotDetector at (x0, y0)."""
        spot = SpotDetector(self.stage, x0, y0, SPOT_WIDTH, name='spot')
        call_in_bluesky_event_loop(spot.connect())
        return spot

    def run(self, plan):
        """Run ``plan``; return its documents (name, doc) and the RunEngine's result."""
        self.docs.clear()
        self.watched.clear()
        result = self.RE(plan)
        return list(self.docs), result

    def holding(self):
        """Wait for the stage to hold; return the setpoints (x, y) from the watcher."""
        def held():
            snap = self.watcher.state()
            return snap if snap.stage.mode == StageState.MODE_HOLDING and all(
                s.mode == AxisState.MODE_HOLDING for s in snap.axes.values()) else None
        snap = wait_until(held, 30.0)
        assert snap is not None, f'stage not holding: {self.watcher.state().mode_name}'
        return snap.axes['x'].setpoint, snap.axes['y'].setpoint


@pytest.fixture(scope='module')
def lab(tmp_path_factory):
    # 120 s: the first start after a change of the core compiles the simulation (numba)
    nodes = stage_node_set(CONFIG, log_dir=tmp_path_factory.mktemp('bluesky_nodes'),
                           ready_timeout=120.0)
    client = watcher = link = None
    try:
        # the tests' participants first, matched as the nodes come up: made after, they
        # took ~3 s more to see the nodes (DDS discovery)
        client = StageClient(timeout=30.0, node_name='bluesky_devices')
        watcher = StageClient(timeout=30.0, node_name='bluesky_watcher')
        nodes.start()
        watcher.wait_ready(60.0)
        lab = Lab(client, watcher)
        link = lab.link
        yield lab
    finally:
        # the link first (it stops handing states to the RunEngine's loop), then the clients
        # (each destroys its node, subscriptions included, then its context)
        if link is not None:
            link.close()
        for c in (client, watcher):
            if c is not None:
                c.close()
        statuses = nodes.stop()
    assert_exited_cleanly(nodes, statuses)


def events_of(docs, stream='primary'):
    """Return the events of ``stream`` in ``docs``, in order."""
    descriptors = {d['uid'] for n, d in docs if n == 'descriptor' and d['name'] == stream}
    return [d for n, d in docs if n == 'event' and d['descriptor'] in descriptors]


def pages_of(docs, stream):
    descriptors = {d['uid'] for n, d in docs if n == 'descriptor' and d['name'] == stream}
    return [d for n, d in docs if n == 'event_page' and d['descriptor'] in descriptors]


def check_step_events(lab, events, requested, spot):
    """Each event's readbacks at its requested point, the watcher and the detector agreeing."""
    assert len(events) == len(requested)
    watched = {seq: (x, y) for seq, x, y in lab.watched}
    rows = []
    for event, (want_x, want_y) in zip(events, requested):
        data = event['data']
        x, y = data['stage-x'], data['stage-y']
        assert abs(x - want_x) < READBACK_TOLERANCE, (event['seq_num'], x, want_x)
        assert abs(y - want_y) < READBACK_TOLERANCE, (event['seq_num'], y, want_y)
        # the readings are the axes' states, stamped with their own time
        wx, wy = watched[event['seq_num']]
        assert abs(wx.position - x) < READBACK_TOLERANCE and abs(wy.position - y) < 100e-9
        stamp = wx.header.stamp.sec + 1e-9 * wx.header.stamp.nanosec
        assert abs(event['timestamps']['stage-x'] - stamp) < 1.0
        assert data['stage-x-mode'] == 'HOLDING' and data['stage-y-mode'] == 'HOLDING'
        assert data['stage-x-setpoint'] == pytest.approx(want_x, abs=1e-12)
        assert_allclose(data['spot-intensity'],
                        spot_intensity(x, y, spot[0], spot[1], SPOT_WIDTH), rtol=1e-3)
        rows.append((event['seq_num'], want_x, want_y, x, y, wx.position,
                     data['spot-intensity']))
    return rows


def print_table(title, rows):
    print(f'\n{title}\n seq  requested x, y (um)   readback x, y (um)   /x/state x (um)  '
          'dev (nm)  spot')
    worst = 0.0
    for seq, wx, wy, x, y, sx, inten in rows:
        dev = max(abs(x - wx), abs(y - wy))
        worst = max(worst, dev)
        print(f'{seq:4d}  {wx * 1e6:9.3f} {wy * 1e6:9.3f}  {x * 1e6:9.3f} {y * 1e6:9.3f}  '
              f'{sx * 1e6:9.3f}  {dev * 1e9:8.1f}  {inten:.4f}')
    print(f'max deviation {worst * 1e9:.1f} nm')


def test_a_5x5_snaking_grid_scan_over_100um(lab):
    x0, y0 = lab.holding()
    spot = lab.spot(x0 + 10e-6, y0 - 20e-6)
    xs = x0 + np.linspace(-50e-6, 50e-6, 5)
    ys = y0 + np.linspace(-50e-6, 50e-6, 5)
    sent = lab.link.goals_sent
    docs, result = lab.run(bp.grid_scan([spot], lab.stage.y, ys[0], ys[-1], 5,
                                        lab.stage.x, xs[0], xs[-1], 5, snake_axes=True))
    assert result.exit_status == 'success'
    start = next(d for n, d in docs if n == 'start')
    assert start['plan_name'] == 'grid_scan' and list(start['shape']) == [5, 5]
    assert list(start['snaking']) == [False, True]
    # rows of y; x forward on even rows, back on odd ones
    requested = [(xs[j if i % 2 == 0 else 4 - j], ys[i]) for i in range(5) for j in range(5)]
    rows = check_step_events(lab, events_of(docs), requested, (x0 + 10e-6, y0 - 20e-6))
    print_table('grid_scan 5 x 5, snaking, 100 um', rows)
    # 25 points, each one goal: the first moves both axes in one (their sets coalesced)
    assert lab.link.goals_sent - sent == 25
    stop = next(d for n, d in docs if n == 'stop')
    assert stop['exit_status'] == 'success' and stop['num_events'] == {'primary': 25}
    descriptor = next(d for n, d in docs if n == 'descriptor')
    assert descriptor['data_keys']['stage-x']['source'] == 'ros:/x/state.position'
    assert descriptor['data_keys']['stage-y-error']['units'] == 'm'


def test_scan_and_list_scan_over_an_axis_with_a_detector(lab):
    x0, y0 = lab.holding()
    spot = lab.spot(x0, y0)
    # the held axis read as a detector: its readback in the events too
    docs, result = lab.run(bp.scan([spot, lab.stage.y], lab.stage.x, x0 - 20e-6, x0 + 20e-6,
                                   5))
    assert result.exit_status == 'success'
    wanted = [(x, y0) for x in x0 + np.linspace(-20e-6, 20e-6, 5)]
    rows = check_step_events(lab, events_of(docs), wanted, (x0, y0))
    print_table('scan over x, 5 points, 40 um', rows)
    points = list(y0 + np.array([5e-6, -15e-6, 30e-6, 0.0]))
    docs, result = lab.run(bp.list_scan([spot, lab.stage.x], lab.stage.y, points))
    assert result.exit_status == 'success'
    rows = check_step_events(lab, events_of(docs), [(x0 + 20e-6, y) for y in points],
                             (x0, y0))
    print_table('list_scan over y, 4 points', rows)


def test_the_stage_moves_both_axes_in_one_goal_and_locates(lab):
    x0, y0 = lab.holding()
    sent = lab.link.goals_sent
    _, result = lab.run(bps.mv(lab.stage, (x0 + 30e-6, y0 - 30e-6)))
    assert result.exit_status == 'success' and lab.link.goals_sent - sent == 1
    location = call_in_bluesky_event_loop(lab.stage.locate())
    assert_allclose(location['setpoint'], (x0 + 30e-6, y0 - 30e-6), atol=1e-12)
    assert_allclose(location['readback'], (x0 + 30e-6, y0 - 30e-6), atol=READBACK_TOLERANCE)
    _, result = lab.run(bps.mv(lab.stage.x, x0, lab.stage.y, y0))   # two sets, one goal
    assert lab.link.goals_sent - sent == 2
    assert_allclose(lab.holding(), (x0, y0), atol=1e-12)
    config = call_in_bluesky_event_loop(lab.stage.x.read_configuration())
    assert config['stage-x-velocity']['value'] == 0.0


def test_the_velocity_configuration_bounds_the_move(lab):
    x0, y0 = lab.holding()
    lab.run(bps.mv(lab.stage.x.velocity, 50e-6))   # 0.05 mm/s: 50 um take 1 s
    try:
        _, result = lab.run(bps.mv(lab.stage.x, x0 + 50e-6))
        assert result.exit_status == 'success'
        slow = lab.link.last_result.elapsed   # from the request: the start delay too
        assert slow >= 1.0, lab.link.last_result
        config = call_in_bluesky_event_loop(lab.stage.x.read_configuration())
        assert config['stage-x-velocity']['value'] == 50e-6
    finally:
        lab.run(bps.mv(lab.stage.x.velocity, 0.0))
    lab.run(bps.mv(lab.stage.x, x0))   # at the stage's own limit, 1 mm/s: 50 ms of motion
    assert lab.link.last_result.elapsed < slow - 0.5, (slow, lab.link.last_result)
    assert_allclose(lab.holding(), (x0, y0), atol=1e-12)


def test_the_um_circle_flown_gives_every_sample_and_the_stage_rms(lab):
    x0, y0 = lab.holding()
    t, cx, cy = regime_profile('um', 1000.0)   # 20 um, 2 s
    docs, result = lab.run(fly_profile(lab.flyer, (t, x0 + cx, y0 + cy)))
    assert result.exit_status == 'success'
    answer = lab.flyer.result   # the FollowProfile result, as the client got it
    assert answer.success and answer.duration == pytest.approx(2.0)
    names = [n for n, _ in docs]
    assert names[0] == 'start' and names[-1] == 'stop'
    assert next(d for n, d in docs if n == 'start')['plan_name'] == 'fly_profile'
    pages = pages_of(docs, 'flyer-samples')
    assert pages, names

    def column(key):
        return np.concatenate([np.asarray(p['data'][key], dtype=float).reshape(-1)
                               for p in pages])
    ex, ey = column('flyer-x-error'), column('flyer-y-error')
    counts = {a: int(np.isfinite(column(f'flyer-{a}-position')).sum()) for a in 'xy'}
    wanted = 0.99 * answer.duration * SAMPLE_RATE
    assert min(counts.values()) >= wanted, (counts, wanted)
    (figures,) = pages_of(docs, 'flyer-result')
    data = {k.removeprefix('flyer-'): v[0] for k, v in figures['data'].items()}
    assert data['collected_x'] == counts['x'] and data['collected_y'] == counts['y']
    assert data['rms_error'] == answer.rms_error and data['max_error'] == answer.max_error
    assert data['samples'] == answer.samples
    # eq. 11 over the documents' own samples is the stage's RMS
    both = np.isfinite(ex) & np.isfinite(ey)
    rms = math.sqrt(np.mean(ex[both] ** 2 + ey[both] ** 2))
    assert_allclose(rms, answer.rms_error, rtol=1e-3)
    tracking = column('flyer-tracking_error')

    def shifted_max(shift):   # x paired with y `shift` samples on: what a misaligned grid gives
        a, b = (ex[shift:], ey[:-shift]) if shift > 0 else (ex[:shift], ey[-shift:])
        return float(np.nanmax(np.hypot(a, b)))
    assert_allclose(np.nanmax(tracking), answer.max_error, rtol=1e-3, err_msg=(
        f'at sample {int(np.nanargmax(tracking))} of {tracking.size}; samples {counts}, the '
        f'stage {answer.samples}; the maximum with y 1 sample off: '
        f'{shifted_max(1):.6g} / {shifted_max(-1):.6g}'))
    # each sample's time: its setpoint is the profile's at that time
    stamps = np.concatenate([np.asarray(p['timestamps']['flyer-x-setpoint']) for p in pages])
    times = (stamps[:, None] + np.arange(100) * data['sample_period']).reshape(-1)
    sx = column('flyer-x-setpoint')
    ok = np.isfinite(sx)
    assert_allclose(sx[ok], x0 + np.interp(times[ok] - data['start_time'], t, cx), atol=5e-9)
    print(f'\nfly um circle: {counts["x"]} x and {counts["y"]} y samples collected '
          f'(>= {wanted:.0f} wanted; the stage counted {answer.samples}); RMS eq. 11 from '
          f'the documents {rms * 1e9:.4f} nm, FollowProfile result {answer.rms_error * 1e9:.4f}'
          f' nm; max {np.nanmax(column("flyer-tracking_error")) * 1e9:.2f} nm vs '
          f'{answer.max_error * 1e9:.2f} nm')
    assert_allclose(lab.holding(), (x0, y0), atol=1e-12)   # the circle closes


def reason_of(failure):
    """Return the stage's words carried by a FailedStatus."""
    cause = failure.__cause__
    assert isinstance(cause, StageClientError), repr(failure)
    return str(cause)


@pytest.mark.parametrize('target, reason', [(1.0, 'outside travel'),
                                            (float('nan'), 'must be finite')])
def test_a_refused_move_fails_the_plan_with_the_reason_and_the_next_plan_runs(
        lab, target, reason):
    x0, y0 = lab.holding()
    spot = lab.spot(x0, y0)
    with pytest.raises(FailedStatus) as failure:
        lab.run(bp.scan([spot], lab.stage.x, x0, target, 2))
    assert reason in reason_of(failure.value)
    stop = next(d for n, d in lab.docs if n == 'stop')
    assert stop['exit_status'] == 'fail' and reason in stop['reason']
    assert_allclose(lab.holding(), (x0, y0), atol=1e-12)
    docs, result = lab.run(bp.scan([spot], lab.stage.x, x0 + 5e-6, x0, 2))
    assert result.exit_status == 'success' and len(events_of(docs)) == 2


def test_a_profile_the_stage_refuses_fails_the_kickoff_with_the_reason(lab):
    x0, y0 = lab.holding()
    t = np.linspace(0.0, 0.01, 11)   # 1 mm in 10 ms: far beyond the axes' 1 mm/s
    with pytest.raises(FailedStatus) as failure:
        lab.run(fly_profile(lab.flyer, (t, x0 + 0.1 * t, np.full_like(t, y0))))
    reason = reason_of(failure.value)
    assert 'refused by /stage/follow_profile' in reason and 'velocity' in reason, reason
    assert_allclose(lab.holding(), (x0, y0), atol=1e-12)
    _, result = lab.run(bps.mv(lab.stage.y, y0 + 1e-6))
    assert result.exit_status == 'success'
    lab.run(bps.mv(lab.stage.y, y0))


@pytest.mark.parametrize('how', ['abort', 'stop'])
def test_interrupting_the_runengine_during_a_move_stops_the_stage(lab, how):
    x0, y0 = lab.holding()
    target = x0 + 1e-3   # 1 mm at 1 mm/s: about 1 s of motion after the 0.3 s start delay
    interrupt = threading.Timer(0.8, getattr(lab.RE, how))
    interrupt.start()
    try:
        with pytest.raises(RunEngineInterrupted):
            lab.run(bp.scan([], lab.stage.x, target, target, 1))
    finally:
        interrupt.join()
    stop = next(d for n, d in lab.docs if n == 'stop')
    assert stop['exit_status'] == ('abort' if how == 'abort' else 'success')
    x_stop, y_stop = lab.holding()
    assert 50e-6 < x_stop - x0 < target - x0 - 100e-6, (x0, x_stop, target)
    assert y_stop == pytest.approx(y0, abs=1e-12)
    # stopped for good, not paused: still there a while later
    threading.Event().wait(0.5)
    assert lab.holding()[0] == pytest.approx(x_stop, abs=1e-12)
    assert lab.RE.state == 'idle'
    _, result = lab.run(bps.mv(lab.stage.x, x0))
    assert result.exit_status == 'success'


def test_aborting_a_fly_scan_cancels_the_profile(lab):
    x0, y0 = lab.holding()
    t, cx, cy = regime_profile('um', 1000.0, duration=4.0)   # back at its start after 4 s
    # prepare ~0.4 s, the profile 1 s after the kickoff: abort about 1 s into it
    interrupt = threading.Timer(2.5, lab.RE.abort)
    interrupt.start()
    try:
        with pytest.raises(RunEngineInterrupted):
            lab.run(fly_profile(lab.flyer, (t, x0 + cx, y0 + cy)))
    finally:
        interrupt.join()
    assert next(d for n, d in lab.docs if n == 'stop')['exit_status'] == 'abort'
    # held on the circle, not back at its start as the whole profile would have ended
    x_stop, y_stop = lab.holding()
    assert math.hypot(x_stop - x0, y_stop - y0) > 2e-6, (x_stop - x0, y_stop - y0)
    _, result = lab.run(bps.mv(lab.stage, (x0, y0)))
    assert result.exit_status == 'success'
