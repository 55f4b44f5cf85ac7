"""The pacer of an axis loop on made-up time: sleeps, samples due, catch-up, skips, stats."""
from piezoworm_ros.core.axis.pacer import LATE_AFTER, Pacer
import pytest

pytestmark = pytest.mark.unit

TS, BP = 1e-4, 2e-3         # 10 kHz samples, 2 ms batches


def make_pacer(clocked=False):
    pacer = Pacer(TS, BP, max_lag=1.0, max_chunk=0.01, clocked=clocked)
    pacer.begin(0.0, 0)
    return pacer


def test_sleeps_until_the_next_slot_then_runs_every_sample_due():
    pacer = make_pacer()
    assert pacer.per_batch == 20 and pacer.max_lag_samples == 10_000
    assert pacer.max_chunk_samples == 100
    assert pacer.wait(0.0005) == pytest.approx(0.0015)
    assert pacer.pace(0.002, 0) == (21, 0)          # samples 0 to 20 are due at 2 ms
    assert pacer.wait(0.002) == pytest.approx(0.002)
    assert pacer.pace(0.004, 21) == (20, 0)
    assert pacer.late == 0 and pacer.worst == pytest.approx(0.0, abs=1e-15)


def test_nothing_due_runs_nothing():
    pacer = make_pacer()
    n, skip = pacer.pace(0.002, 21)        # every sample due has run
    assert n <= 0 and skip == 0


def test_a_late_wake_up_is_counted_and_the_next_slot_is_on_the_grid():
    pacer = make_pacer()
    pacer.pace(0.002 + LATE_AFTER / 2, 0)            # late, but within LATE_AFTER
    assert pacer.late == 0
    assert pacer.pace(0.0075, 26) == (50, 0)        # 3.5 ms late: the backlog at once
    assert pacer.late == 1 and pacer.worst == pytest.approx(0.0035)
    assert pacer.next_wake == pytest.approx(0.008)  # the next slot of the grid, not 6 ms
    assert pacer.wait(0.0075) == pytest.approx(0.0005)


def test_a_backlog_is_caught_up_in_chunks_without_sleeping():
    pacer = make_pacer()
    assert pacer.pace(0.5, 0) == (100, 0)           # 0.5 s behind: the most at once
    assert pacer.wait(0.5) == 0.0                   # ... and on at once
    k = 100
    while True:
        n, skip = pacer.pace(0.5, k)
        assert skip == 0
        if n <= 0:
            break
        k += n
    assert k == 5001 and pacer.skipped == 0         # every sample due, none skipped


def test_beyond_max_lag_the_excess_is_skipped():
    pacer = make_pacer()
    n, skip = pacer.pace(3.0, 0)
    assert (n, skip) == (100, 30_001 - 10_000)      # a second is caught up, not more
    assert pacer.skipped == skip
    assert pacer.next_wake == pytest.approx(3.0 - skip * TS)   # on the paused time base


def test_a_clocked_backend_paces_itself():
    pacer = make_pacer(clocked=True)
    assert pacer.wait(0.0) == 0.0
    assert pacer.pace(5.0, 0) == (20, 0) and pacer.late == 0


def test_statistics_count_batches_and_rate_over_a_wall_clock_window():
    pacer = make_pacer()
    pacer.pace(0.0035, 0)                           # late by 1.5 ms
    first = pacer.count(0.5, 20, 10_000.0, 0.5)
    assert first.batches == 1 and first.late_batches == 1 and first.achieved_rate == 0.0
    assert first.samples == 20 and first.elapsed == 0.5 and first.nominal_rate == 10_000.0
    assert first.window_late_batches == 0           # no window has closed yet
    st = pacer.count(1.0, 10_000, 10_000.0, 1.0)
    assert st.achieved_rate == pytest.approx(10_000.0)
    assert st.window_late_batches == 1 and st.window_worst_lateness == pytest.approx(0.0015)
    st = pacer.count(2.0, 20_000, 10_000.0, 2.0)    # a window without a late batch
    assert st.window_late_batches == 0 and st.window_worst_lateness == 0.0
    assert st.late_batches == 1 and st.worst_lateness == pytest.approx(0.0015)


def test_idle_wake_ups_come_every_idle_period_and_an_early_one_restarts_the_grid():
    pacer = Pacer(TS, BP, max_lag=1.0, max_chunk=0.01, idle_period=0.01)
    pacer.begin(0.0, 0)
    assert pacer.pace(0.002, 0, idle=True) == (21, 0)
    assert pacer.wait(0.002) == pytest.approx(0.01)           # the next slot at 12 ms
    assert pacer.pace(0.012, 21, idle=True) == (100, 0)       # 10 ms of samples at once
    # woken at 15 ms by a command, 7 ms before the slot: what is due runs, not late
    assert pacer.pace(0.015, 121, idle=False) == (30, 0)
    assert pacer.late == 0 and pacer.worst < LATE_AFTER
    assert pacer.next_wake == pytest.approx(0.017)            # short batches from there
