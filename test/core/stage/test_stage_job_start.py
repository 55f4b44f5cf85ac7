"""When a stage job starts moving: start_delay after the request, its first chunk's lead kept."""
from piezoworm_ros.core.axis.interface import MODE_HOLDING
from piezoworm_ros.core.planning.planner import MoveLimits
from piezoworm_ros.core.planning.stage_plan import plan_stage_move
from piezoworm_ros.core.stage.job import (AxisView, FIRST_CHUNK_LEAD, JobSettings, SendChunk,
                                          StageJob, StopAxes)
import pytest

pytestmark = pytest.mark.unit

LIM = [MoveLimits(1e-3, 1e-2, 1.0), MoveLimits(1e-3, 1e-2, 1.0)]
SETTINGS = JobSettings(start_delay=0.3)


def move_job(created=None):
    job = StageJob('move', 'move_to', lambda start, t0: plan_stage_move(
        start, [50e-6, 0.0], LIM, t0, axis_names=['x', 'y']), SETTINGS, 2, ['x', 'y'])
    job.created = created
    return job


def holding(stamp, stop_stamp):
    """Both axes holding at 0, seen at ``stamp``, having carried out the stop of ``stop_stamp``."""
    return [AxisView(stamp, stamp, 0.0, 0.0, MODE_HOLDING, stop_stamp=stop_stamp)
            for _ in range(2)]


def planned_after(job, stop_at, round_trip):
    """Step ``job`` at ``stop_at`` (its stop) and when its stop is seen carried out."""
    first = job.step(stop_at, holding(stop_at - 0.05, -1.0))
    assert [type(a) for a in first] == [StopAxes]
    done = stop_at + round_trip
    actions = job.step(done, holding(done - 0.001, stop_at))
    assert any(isinstance(a, SendChunk) for a in actions)
    return done


@pytest.mark.parametrize('round_trip', [0.005, 0.015, 0.029])
def test_the_motion_starts_start_delay_after_the_request_whatever_the_stop_took(round_trip):
    """The stop's round trip and the time before the first step come out of the lead."""
    job = move_job(created=10.0)
    planned_after(job, 10.03, round_trip)
    assert job.plan.start_time == pytest.approx(10.0 + SETTINGS.start_delay, abs=1e-12)


@pytest.mark.parametrize('round_trip', [0.061, 0.5])
def test_the_first_chunk_keeps_its_lead_when_the_stop_takes_long(round_trip):
    job = move_job(created=10.0)
    done = planned_after(job, 10.0, round_trip)
    assert job.plan.start_time == pytest.approx(done + FIRST_CHUNK_LEAD * SETTINGS.start_delay,
                                                abs=1e-12)


def test_a_job_without_a_request_time_counts_from_its_first_step():
    job = move_job()
    planned_after(job, 10.0, 0.02)
    assert job.created == 10.0
    assert job.plan.start_time == pytest.approx(10.0 + SETTINGS.start_delay, abs=1e-12)
