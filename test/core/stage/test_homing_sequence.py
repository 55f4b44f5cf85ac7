"""
The stage's homing sequence fed made-up answers of its axes: every outcome and its message.

A fake axis answers each ~/home goal the sequence sends (accepted or rejected, then a
result), as the axis nodes' actions do towards the stage node; nothing runs in between.
"""
import math

from piezoworm_ros.core.stage.homing_sequence import CancelAxisHoming, HomeAxis, HomingSequence
from piezoworm_ros.core.stage.job import Finish
import pytest

pytestmark = pytest.mark.unit

AXES = ['x', 'y']


def finish_of(actions):
    """Return the one Finish among ``actions`` (their last)."""
    assert isinstance(actions[-1], Finish), actions
    assert sum(isinstance(a, Finish) for a in actions) == 1
    return actions[-1]


def test_the_axes_are_homed_in_order_with_the_goal_passed_on():
    seq = HomingSequence(AXES, direction=-1, max_velocity=5e-4)
    assert seq.start() == [HomeAxis(0, -1, 5e-4)]
    assert seq.on_goal_response(True) == []
    assert seq.on_result(True, 1e-3, 'homed') == [HomeAxis(1, -1, 5e-4)]
    assert seq.on_goal_response(True) == []
    fin = finish_of(seq.on_result(True, 2e-3, 'homed'))
    assert fin.outcome == 'succeed'
    assert fin.message == 'homed x index at 1.000000 mm, y index at 2.000000 mm'
    assert fin.fields == {'index_position': 2e-3}
    assert seq.done and seq.finished is fin
    assert seq.found == [('x', 1e-3), ('y', 2e-3)]


def test_a_failed_axis_is_named_and_the_axes_after_it_are_not_homed():
    seq = HomingSequence(AXES)
    seq.start()
    seq.on_goal_response(True)
    fin = finish_of(seq.on_result(False, math.nan, 'no index mark within 30 mm'))
    assert fin.outcome == 'abort'
    assert fin.message == 'axis x failed to home: no index mark within 30 mm'
    assert math.isnan(fin.fields['index_position'])


def test_a_failed_second_axis_reports_its_index_position():
    seq = HomingSequence(AXES)
    seq.start()
    seq.on_goal_response(True)
    seq.on_result(True, 1e-3, 'homed')
    seq.on_goal_response(True)
    fin = finish_of(seq.on_result(False, 4e-3, 'index mark beyond the travel'))
    assert fin.message == 'axis y failed to home: index mark beyond the travel'
    assert fin.fields == {'index_position': 4e-3}


def test_a_rejected_goal_ends_the_run():
    seq = HomingSequence(AXES)
    seq.start()
    fin = finish_of(seq.on_goal_response(False))
    assert (fin.outcome, fin.message) == ('abort', 'axis x: its ~/home goal was rejected')
    assert seq.on_result(True, 1e-3, 'homed') == []   # nothing after the finish


def test_cancel_stops_the_axis_being_homed_and_ends_canceled_with_its_message():
    seq = HomingSequence(AXES)
    seq.start()
    seq.on_goal_response(True)
    assert seq.cancel() == [CancelAxisHoming(0)]
    fin = finish_of(seq.on_result(False, math.nan, 'canceled: controlled stop, not homed'))
    assert fin.outcome == 'cancel'
    assert fin.message == 'canceled while homing axis x (canceled: controlled stop, not homed)'


def test_end_aborts_with_its_reason_and_the_first_reason_stays():
    seq = HomingSequence(AXES)
    seq.start()
    seq.on_goal_response(True)
    seq.on_result(True, 1e-3, 'homed')
    seq.on_goal_response(True)
    assert seq.end('stopped by ~/stop') == [CancelAxisHoming(1)]
    assert seq.end('stage node shutting down') == []
    fin = finish_of(seq.on_result(False, math.nan, 'canceled: controlled stop, not homed'))
    assert fin.outcome == 'abort'
    assert fin.message == ('stopped by ~/stop while homing axis y (canceled: controlled '
                           'stop, not homed)')


def test_a_cancel_after_a_stop_keeps_the_stop_reason_but_ends_canceled():
    seq = HomingSequence(AXES)
    seq.start()
    seq.on_goal_response(True)
    assert seq.end('stopped by ~/stop') == [CancelAxisHoming(0)]
    assert seq.cancel() == []
    fin = finish_of(seq.on_result(False, math.nan, 'canceled'))
    assert (fin.outcome, fin.message) == ('cancel',
                                          'stopped by ~/stop while homing axis x (canceled)')


def test_an_end_before_the_goal_is_accepted_cancels_it_once_accepted():
    seq = HomingSequence(AXES)
    seq.start()
    assert seq.end('stopped by ~/stop') == []            # no accepted goal to cancel yet
    assert seq.on_goal_response(True) == [CancelAxisHoming(0)]
    fin = finish_of(seq.on_result(True, 1e-3, 'homed'))   # it homed before the cancel came
    assert fin.outcome == 'abort' and fin.message == 'stopped by ~/stop while homing axis x ' \
        '(homed)'


def test_an_end_between_two_axes_cancels_the_next_axis_once_accepted():
    seq = HomingSequence(AXES)
    seq.start()
    seq.on_goal_response(True)
    assert seq.on_result(True, 1e-3, 'homed') == [HomeAxis(1, 0, 0.0)]
    assert seq.end('stopped by ~/stop') == []            # x's goal has ended, y's not taken
    assert seq.on_goal_response(True) == [CancelAxisHoming(1)]


def test_nothing_happens_after_the_finish():
    seq = HomingSequence(['x'])
    seq.start()
    seq.on_goal_response(True)
    finish_of(seq.on_result(True, 1e-3, 'homed'))
    assert seq.end('stopped by ~/stop') == [] and seq.cancel() == []
    assert seq.on_goal_response(True) == [] and seq.on_result(True, 0.0, '') == []
    assert seq.finished.outcome == 'succeed'


def test_a_run_needs_an_axis():
    with pytest.raises(ValueError):
        HomingSequence([])
