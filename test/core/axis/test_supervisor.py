"""The supervisor of an axis loop: modes, refusals, settling and stalls, on made-up batches."""
from types import SimpleNamespace

from piezoworm_ros.core.axis.interface import (MODE_DISABLED, MODE_FAULT, MODE_HOLDING,
                                               MODE_MOVING)
from piezoworm_ros.core.axis.limits import LoopLimits
from piezoworm_ros.core.axis.supervisor import MotionRefused, Supervisor
import pytest

pytestmark = pytest.mark.unit

LIMITS = LoopLimits(stall_time=0.02, stall_min_error=1e-6)
SIGNALS = SimpleNamespace(lower_limit=2.0, upper_limit=8.0)


def test_mode_is_fault_then_disabled_then_the_references():
    sup = Supervisor()
    assert sup.mode(MODE_MOVING) == MODE_MOVING and sup.supervising
    sup.enabled = False
    assert sup.mode(MODE_MOVING) == MODE_DISABLED and not sup.supervising
    assert sup.enter_fault('backend: lost') and not sup.enter_fault('second')
    assert sup.mode(MODE_HOLDING) == MODE_FAULT and sup.fault == 'backend: lost'
    sup.clear_fault()
    sup.enabled = True
    assert sup.mode(MODE_HOLDING) == MODE_HOLDING


def test_the_following_error_is_checked_only_while_supervising():
    sup = Supervisor()
    assert sup.error_limit(LIMITS) == LIMITS.following_error_limit
    sup.enter_fault('x')
    assert sup.error_limit(LIMITS) == float('inf')


def test_motion_is_refused_with_the_reason():
    sup = Supervisor()
    sup.check_motion()                       # healthy and enabled: may move
    sup.enabled = False
    with pytest.raises(MotionRefused, match='disabled'):
        sup.check_motion()
    sup.enter_fault('stall')
    with pytest.raises(MotionRefused, match=r'in fault \(stall\); call reset_fault'):
        sup.check_motion()


def test_a_move_settles_after_its_end_once_within_tolerance_for_the_settle_time():
    sup = Supervisor()
    move_id = sup.begin_move(1e-4, tolerance=1e-8, settle_time=0.01, end_time=0.1)
    assert sup.move_id == move_id == 1 and not sup.move_settled
    controller = SimpleNamespace(extender_signal=5.0, switch_count=0)

    def batch(t, mean):
        return sup.judge(t, 1e-4, 1e-4, mean, LIMITS, controller, SIGNALS)

    batch(0.09, 1e-4)                        # within, but before the end: not yet
    batch(0.100, 1e-4)
    batch(0.105, 1e-4 + 2e-8)                # out of tolerance: starts again
    batch(0.108, 1e-4)
    batch(0.116, 1e-4)
    assert not sup.move_settled
    assert batch(0.119, 1e-4) == '' and sup.move_settled
    assert sup.begin_move(0.0, 1e-8, 0.0, 0.0) == 2 and not sup.move_settled


@pytest.mark.parametrize('switches, extender, why', [
    (1, 5.0, 'clamps switching'), (0, 8.5, 'extender at its limit'), (0, 5.0, '')])
def test_a_growing_error_without_progress_is_a_stall(switches, extender, why):
    sup = Supervisor()
    controller = SimpleNamespace(extender_signal=extender, switch_count=0)
    assert sup.judge(0.0, 10e-6, 0.0, 0.0, LIMITS, controller, SIGNALS) == ''
    controller.switch_count = switches
    assert sup.judge(0.01, 12e-6, 0.0, 0.0, LIMITS, controller, SIGNALS) == ''
    result = sup.judge(0.02, 15e-6, 0.1e-6, 0.0, LIMITS, controller, SIGNALS)
    if why:
        assert result.startswith('stall: error grew from 1e-05 m to 1.49e-05 m in 0.02 s')
        assert result.endswith(f'with no progress ({why})')
    else:
        assert result == ''


def test_progress_or_a_small_error_is_no_stall():
    sup = Supervisor()
    controller = SimpleNamespace(extender_signal=9.0, switch_count=0)
    sup.judge(0.0, 10e-6, 0.0, 0.0, LIMITS, controller, SIGNALS)
    assert sup.judge(0.02, 20e-6, 5e-6, 0.0, LIMITS, controller, SIGNALS) == ''   # moving on
    assert sup.judge(0.03, 1e-7, 0.0, 0.0, LIMITS, controller, SIGNALS) == ''     # small
    assert sup.judge(0.05, 20e-6, 0.0, 0.0, LIMITS, controller, SIGNALS) == ''    # watch anew
