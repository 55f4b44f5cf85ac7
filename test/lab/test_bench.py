"""Tests of the ``piezoworm_bench`` console script (runs the real closed-loop simulation)."""

import json
import math

from piezoworm_ros.core.control.controller import switching_aware_parameters
from piezoworm_ros.core.model.lab_model import model_parameters
from piezoworm_ros.lab import bench
import pytest

pytestmark = pytest.mark.unit

REGIME_KEYS = ('rms_error_m', 'extent_m', 'switches')


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_count(v):
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def test_quick_json_run(capsys):
    """``main(['--json', '--quick'])`` prints one JSON object with every key, finite values."""
    status = bench.main(['--json', '--quick', '--controller', 'paper'])
    text = capsys.readouterr().out
    assert status == 0
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, 'exactly one JSON object, nothing else on stdout'
    data = json.loads(lines[0])

    tf = data['plant_tf']
    assert len(tf['num']) == 5 and len(tf['den']) == 5
    assert all(_is_number(v) for v in tf['num'] + tf['den'])

    s1 = data['step_1um']
    for key in ('overshoot_m', 'settle_time_s', 'steady_error_m'):
        assert _is_number(s1[key]), key
        assert s1[key] >= 0.0

    s100 = data['step_100um']
    assert len(s100['final_positions_m']) == 5
    assert all(_is_number(v) for v in s100['final_positions_m'])
    assert _is_number(s100['final_spread_m'])
    assert s100['final_spread_m'] == pytest.approx(
        max(s100['final_positions_m']) - min(s100['final_positions_m']))
    assert _is_count(s100['switches'])

    sine = data['sine_1hz_20um']
    for key in ('peak_error_m', 'peak_error_between_switches_m'):
        assert _is_number(sine[key]) and sine[key] >= 0.0, key
    assert _is_count(sine['switches'])

    for scale in ('nm', 'um', 'mm'):
        regime = data['regimes'][scale]
        for key in REGIME_KEYS:
            assert key in regime, (scale, key)
        assert _is_number(regime['rms_error_m']) and regime['rms_error_m'] > 0.0
        assert _is_number(regime['extent_m'])
        assert _is_count(regime['switches'])
    assert data['regimes']['um']['extent_m'] == pytest.approx(
        100 * data['regimes']['nm']['extent_m'])
    assert data['regimes']['mm']['extent_m'] == pytest.approx(
        100 * data['regimes']['um']['extent_m'])
    assert _is_number(data['realtime_factor']) and data['realtime_factor'] > 0.0

    # Loose physical sanity (the acceptance figures are for the full run, see the report).
    assert tf['num'][1] == pytest.approx(0.282, abs=0.005)
    assert s100['switches'] > 0, 'a 100 um step needs clamp switches'
    assert abs(s100['final_positions_m'][0] - 100e-6) < 1e-6
    assert data['regimes']['nm']['switches'] == 0
    assert data['regimes']['um']['switches'] > 0
    assert sine['switches'] > 0


def _summary(settle=0.006):
    regime = {'rms_error_m': 1e-8, 'extent_m': 2e-7, 'switches': 0, 'duration_s': 0.2,
              'full_duration_s': 0.2, 'encoder_noise_3sigma_m': 2e-8}
    return {
        'plant_tf': {'num': list(bench.EQ9_NUM), 'den': list(bench.EQ9_DEN),
                     'dc_gain_m_per_v': 0.656e-6},
        'step_1um': {'overshoot_m': 0.0, 'settle_time_s': settle, 'steady_error_m': 3e-9,
                     'steady_measured_error_m': 5e-9, 'worst_overshoot_m': 2e-9,
                     'worst_settle_time_s': settle},
        'step_100um': {'final_positions_m': [1e-4] * 5, 'final_spread_m': 0.0,
                       'final_error_max_m': 0.0, 'switches': 30, 'switches_per_run': [30] * 5},
        'sine_1hz_20um': {'peak_error_m': 4e-7, 'peak_error_at_switches_m': 4e-7,
                          'peak_error_between_switches_m': 2e-7,
                          'peak_true_error_at_switches_m': 3.5e-7, 'switches': 40},
        'regimes': {'nm': dict(regime), 'um': dict(regime, extent_m=2e-5),
                    'mm': dict(regime, extent_m=2e-3)},
        'realtime_factor': 42.0,
        'realtime_factor_cpu': 43.0,
    }


def test_table_has_units_and_paper_figures():
    table = bench.format_table(_summary())
    assert '6 ms' in table and 'about 10 ms' in table
    assert '1.72 um' in table and '1.85 um' in table and '8 nm' in table
    assert '42.0 x' in table
    assert 'not settled' in bench.format_table(_summary(settle=math.inf))


def test_non_finite_values_become_null_in_json():
    cleaned = bench._finite_json({'a': math.inf, 'b': [1.0, math.nan], 'c': 2})
    assert cleaned == {'a': None, 'b': [1.0, None], 'c': 2}
    json.dumps(cleaned, allow_nan=False)


def test_help_exits_cleanly(capsys):
    with pytest.raises(SystemExit) as exc:
        bench.main(['--help'])
    assert exc.value.code == 0
    assert '--json' in capsys.readouterr().out


def test_improved_controller_beats_the_paper_controller(capsys):
    """Same plant, same noise: the improved controller tracks the um regime better."""
    assert bench.main(['--json', '--quick', '--controller', 'both']) == 0
    data = json.loads(capsys.readouterr().out)
    improved = data['improved']
    assert improved['controller'] == 'improved' and data['controller'] == 'paper'
    for scale in ('um', 'mm'):
        assert improved['regimes'][scale]['rms_error_m'] < \
            0.5 * data['regimes'][scale]['rms_error_m'], scale
    assert improved['sine_1hz_20um']['peak_error_m'] < data['sine_1hz_20um']['peak_error_m']


def test_model_option_nests_the_same_layout(capsys, monkeypatch):
    """``--model lab`` has ideal's layout; ``both`` nests them; three controllers by default."""
    seen = []

    def fake_run(params, quick=False, keep_traces=False):
        seen.append(params)
        return bench.BenchResult(_summary(), {'sine_1hz_20um': None})

    monkeypatch.setattr(bench, 'run_benchmark', fake_run)
    layouts = {}
    for model in ('ideal', 'lab'):
        assert bench.main(['--json', '--quick', '--model', model]) == 0
        layouts[model] = json.loads(capsys.readouterr().out)
    assert layouts['ideal'].keys() == layouts['lab'].keys()
    assert layouts['ideal']['switching_aware']['controller'] == 'switching_aware'
    assert layouts['ideal']['improved']['controller'] == 'improved'
    assert layouts['ideal']['controller'] == 'paper'
    assert len(seen) == 6
    assert seen[0].hysteresis.width == 0.0 and seen[3].hysteresis.width > 0.0
    assert bench.main(['--json', '--quick', '--model', 'both']) == 0
    both = json.loads(capsys.readouterr().out)
    assert set(both) == {'ideal', 'lab'}
    assert both['lab'].keys() == layouts['lab'].keys()
    assert bench.main(['--quick', '--model', 'lab']) == 0
    table = capsys.readouterr().out
    assert 'lab model, switching-aware' in table and 'lab model, paper controller' in table


def test_ilc_repeats_with_and_without_learning():
    """Pass 1 is the same run either way; later passes differ only by what was learnt."""
    ilc = bench.run_ilc(switching_aware_parameters(model_parameters('ideal')), 'um', passes=2)
    assert ilc['passes'] == 2 and len(ilc['rms_error_m']) == 2
    assert len(ilc['rms_error_no_learning_m']) == 2
    assert ilc['rms_error_m'][0] == ilc['rms_error_no_learning_m'][0]
    assert ilc['rms_error_m'][1] != ilc['rms_error_no_learning_m'][1]
    # the part that differs between passes is there (the encoder's noise) and below the total
    assert 0.0 < ilc['non_repeatable_rms_m'] < max(ilc['rms_error_no_learning_m'])
    assert ilc['settings'] == bench.ILC_SETTINGS
