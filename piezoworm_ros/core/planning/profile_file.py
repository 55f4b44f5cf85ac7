"""
Timed XY profiles read from files: CSV rows of t, x, y or a JSON trajectory.

CSV: one row per point, ``t, x, y`` (s from the start, m absolute); an optional first row
of column names (``t,x,y``, any case); blank lines and ``#`` comments are skipped.

JSON, either of:

- ``{"t": [...], "x": [...], "y": [...]}``
- a ``trajectory_msgs/JointTrajectory`` as JSON: ``{"joint_names": ["x", "y"], "points":
  [{"positions": [x, y], "time_from_start": t}, ...]}`` where ``time_from_start`` is s, or
  ``{"sec": ..., "nanosec": ...}``; the joints may come in any order.

Every problem is a :class:`ProfileFileError` naming the file and the place.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
from piezoworm_ros.core.errors import finite_float, PiezowormError

__all__ = ['ProfileFileError', 'parse_profile_csv', 'parse_profile_json', 'read_profile']


class ProfileFileError(PiezowormError, ValueError):
    """A profile file that cannot be read as t, x, y."""


def _number(value: object, where: str) -> float:
    return finite_float(where, value, ProfileFileError)


def _arrays(rows: list[tuple[float, float, float]], where: str):
    if len(rows) < 2:
        raise ProfileFileError(f'{where}: a profile needs at least 2 points, got {len(rows)}')
    data = np.array(rows, dtype=float)
    return data[:, 0], data[:, 1], data[:, 2]


def parse_profile_csv(text: str, where: str = 'CSV'):
    """
    Read ``(t, x, y)`` arrays from CSV text (see the module docstring).

    Parameters
    ----------
    text : str
        The CSV text.
    where : str
        What the text is, for the messages (a file name).

    Returns
    -------
    t, x, y : ndarray
        Times (s) and positions (m), at least two points.

    Raises
    ------
    ProfileFileError
        Naming the line of the first problem.

    """
    rows = []
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [c.strip() for c in row]
        if not cells or not any(cells) or cells[0].startswith('#'):
            continue
        if not rows and [c.lower() for c in cells] == ['t', 'x', 'y']:
            continue
        if len(cells) != 3:
            raise ProfileFileError(f'{where} line {lineno}: expected 3 columns t, x, y, '
                                   f'got {len(cells)}')
        rows.append(tuple(_number(c, f'{where} line {lineno}') for c in cells))
    return _arrays(rows, where)


def _seconds(value: object, where: str) -> float:
    if isinstance(value, dict):
        return (_number(value.get('sec', 0), f'{where} sec')
                + _number(value.get('nanosec', 0), f'{where} nanosec') * 1e-9)
    return _number(value, where)


def parse_profile_json(text: str, where: str = 'JSON'):
    """
    Read ``(t, x, y)`` arrays from JSON text (see the module docstring).

    Parameters
    ----------
    text : str
        The JSON text.
    where : str
        What the text is, for the messages (a file name).

    Returns
    -------
    t, x, y : ndarray
        Times (s) and positions (m), at least two points.

    Raises
    ------
    ProfileFileError
        Naming the place of the first problem.

    """
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ProfileFileError(f'{where}: not JSON: {exc.msg} at line {exc.lineno}') from None
    if not isinstance(data, dict):
        raise ProfileFileError(f'{where}: expected an object with t, x, y or joint_names, '
                               'points')
    if all(k in data for k in 'txy'):
        columns = [data[k] for k in 'txy']
        if not all(isinstance(c, list) for c in columns) or len({len(c) for c in columns}) != 1:
            raise ProfileFileError(f'{where}: t, x and y must be lists of one length')
        rows = [tuple(_number(v, f'{where} {k}[{i}]') for k, v in zip('txy', vals))
                for i, vals in enumerate(zip(*columns))]
        return _arrays(rows, where)
    names, points = data.get('joint_names'), data.get('points')
    if not isinstance(names, list) or not isinstance(points, list):
        raise ProfileFileError(f'{where}: expected t, x, y lists or joint_names and points')
    if sorted(map(str, names)) != ['x', 'y']:
        raise ProfileFileError(f'{where}: joint_names must be x and y, got {names!r}')
    ix, iy = names.index('x'), names.index('y')
    rows = []
    for i, point in enumerate(points):
        at = f'{where} points[{i}]'
        if not isinstance(point, dict) or not isinstance(point.get('positions'), list) \
                or len(point['positions']) != 2 or 'time_from_start' not in point:
            raise ProfileFileError(f'{at}: expected positions [2 numbers] and time_from_start')
        rows.append((_seconds(point['time_from_start'], f'{at} time_from_start'),
                     _number(point['positions'][ix], f'{at} x'),
                     _number(point['positions'][iy], f'{at} y')))
    return _arrays(rows, where)


def read_profile(path: str | Path):
    """
    Read ``(t, x, y)`` arrays from a ``.csv`` or ``.json`` file (by its suffix).

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    t, x, y : ndarray
        Times (s) and positions (m).

    Raises
    ------
    ProfileFileError
        If the file cannot be read or parsed, or its suffix is neither.

    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ProfileFileError(f'{path}: no such file') from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProfileFileError(f'{path}: cannot be read ({exc})') from None
    suffix = path.suffix.lower()
    if suffix == '.json':
        return parse_profile_json(text, str(path))
    if suffix == '.csv':
        return parse_profile_csv(text, str(path))
    raise ProfileFileError(f'{path}: unknown profile format {suffix!r} (use .csv or .json)')
