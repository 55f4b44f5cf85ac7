"""Lengths and speeds from text (core.units) and profiles from files (core.profile_file)."""
import json
import math

from hypothesis import given
from hypothesis import strategies as st
import numpy as np
from numpy.testing import assert_allclose
from piezoworm_ros.core.planning.profile_file import (parse_profile_csv, parse_profile_json,
                                                      ProfileFileError, read_profile)
from piezoworm_ros.core.units import (format_length, LENGTH_UNITS, parse_length, parse_speed,
                                      UnitError)
import pytest

pytestmark = pytest.mark.unit

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@pytest.mark.parametrize('text, metres', [
    ('1mm', 1e-3), ('500um', 5e-4), ('20nm', 2e-8), ('20 nm', 2e-8), ('1e-3', 1e-3),
    ('-2.5mm', -2.5e-3), ('+.5 um', 5e-7), ('3µm', 3e-6), ('3μm', 3e-6), ('0.001 m', 1e-3),
    ('  7nm ', 7e-9), ('1E2nm', 1e-7),
])
def test_lengths(text, metres):
    assert parse_length(text) == pytest.approx(metres, rel=1e-12)


@pytest.mark.parametrize('text', ['', 'mm', '1 km', '1inch', '1mm/s', 'nan', 'inf', '1e400',
                                  '1..2mm', '--1mm', '1 m m', '0x10'])
def test_bad_lengths_are_refused_with_the_text(text):
    with pytest.raises(UnitError) as exc:
        parse_length(text)
    assert repr(text) in str(exc.value)
    assert '\n' not in str(exc.value)


@pytest.mark.parametrize('metres, text', [
    (1e-3, '1 mm'), (-2.5e-3, '-2.5 mm'), (0.999e-3, '999 um'), (1e-6, '1 um'),
    (1.23456e-7, '123 nm'), (0.0, '0 nm'), (math.inf, 'inf'), (math.nan, 'nan'),
])
def test_format_length(metres, text):
    assert format_length(metres) == text


@given(st.floats(min_value=1e-9, max_value=1.0))
def test_a_formatted_length_reads_back_to_three_digits(metres):
    assert parse_length(format_length(metres).replace(' ', '')) == pytest.approx(metres,
                                                                                 rel=5e-3)


@pytest.mark.parametrize('text, speed', [('1mm/s', 1e-3), ('1mm', 1e-3), ('100 um / s', 1e-4),
                                         ('1e-4', 1e-4)])
def test_speeds(text, speed):
    assert parse_speed(text) == pytest.approx(speed, rel=1e-12)


@given(value=finite, unit=st.sampled_from(sorted(LENGTH_UNITS)), space=st.sampled_from(['', ' ']))
def test_any_number_with_any_unit_round_trips(value, unit, space):
    assert parse_length(f'{value!r}{space}{unit}') == pytest.approx(value * LENGTH_UNITS[unit],
                                                                    rel=1e-12, abs=1e-300)


@given(st.text(max_size=12))
def test_arbitrary_text_is_a_number_or_a_unit_error(text):
    try:
        value = parse_length(text)
    except UnitError:
        return
    assert math.isfinite(value)


def test_non_text_is_refused():
    with pytest.raises(UnitError, match='must be text'):
        parse_length(1.0)


# ----------------------------------------------------------------------------- profile files

def test_csv_with_header_comments_and_blank_lines():
    t, x, y = parse_profile_csv('# a line\nt,x,y\n0, 0, 0\n\n0.5, 1e-6, 2e-6\n1.0,2e-6,4e-6\n')
    assert_allclose(t, [0.0, 0.5, 1.0])
    assert_allclose(x, [0.0, 1e-6, 2e-6])
    assert_allclose(y, [0.0, 2e-6, 4e-6])


@pytest.mark.parametrize('text, match', [
    ('0,0\n1,1\n', 'line 1: expected 3 columns'),
    ('0,0,0\n1,a,0\n', "line 2 must be a number, got 'a'"),
    ('0,0,0\n1,nan,0\n', 'line 2 must be finite'),
    ('0,0,0\n', 'at least 2 points'),
])
def test_bad_csv(text, match):
    with pytest.raises(ProfileFileError, match=match):
        parse_profile_csv(text)


def test_json_columns_and_trajectory_agree():
    cols = {'t': [0.0, 0.25, 1.5], 'x': [1e-6, 2e-6, 3e-6], 'y': [0.0, -1e-6, -2e-6]}
    traj = {'joint_names': ['y', 'x'], 'points': [
        {'positions': [0.0, 1e-6], 'time_from_start': 0.0},
        {'positions': [-1e-6, 2e-6], 'time_from_start': {'sec': 0, 'nanosec': 250000000}},
        {'positions': [-2e-6, 3e-6], 'time_from_start': {'sec': 1, 'nanosec': 500000000}}]}
    a = parse_profile_json(json.dumps(cols))
    b = parse_profile_json(json.dumps(traj))
    for u, v in zip(a, b):
        assert_allclose(u, v)


@pytest.mark.parametrize('data, match', [
    ('[1, 2]', 'expected an object'),
    ('{"t": [0, 1], "x": [0], "y": [0, 1]}', 'lists of one length'),
    ('{"joint_names": ["x", "z"], "points": []}', 'joint_names must be x and y'),
    ('{"joint_names": ["x", "y"], "points": [{"positions": [0]}]}', r'points\[0\]'),
    ('{"t": [0, 1], "x": [0, true], "y": [0, 1]}', r'x\[1\] must be a number'),
    ('{"t": ', 'not JSON'),
])
def test_bad_json(data, match):
    with pytest.raises(ProfileFileError, match=match):
        parse_profile_json(data)


@given(rows=st.lists(st.tuples(finite, finite, finite), min_size=2, max_size=20))
def test_csv_round_trips_any_finite_rows(rows):
    text = '\n'.join(','.join(repr(v) for v in row) for row in rows)
    t, x, y = parse_profile_csv(text)
    assert_allclose(np.column_stack([t, x, y]), np.array(rows), rtol=0, atol=0)


def test_read_profile_by_suffix(tmp_path):
    (tmp_path / 'p.csv').write_text('0,0,0\n1,1e-6,0\n')
    (tmp_path / 'p.json').write_text('{"t": [0, 1], "x": [0, 1e-6], "y": [0, 0]}')
    (tmp_path / 'p.txt').write_text('')
    for name in ('p.csv', 'p.json'):
        assert_allclose(read_profile(tmp_path / name)[1], [0.0, 1e-6])
    with pytest.raises(ProfileFileError, match='unknown profile format'):
        read_profile(tmp_path / 'p.txt')
    with pytest.raises(ProfileFileError, match='no such file'):
        read_profile(tmp_path / 'missing.csv')
