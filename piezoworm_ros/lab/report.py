"""
``piezoworm report BAG``: plots, a table and one ``index.html`` from a recorded bag.

Jobs are the goals seen on the stage's action status streams (``/<stage>/<action>/_action/
status``: a goal from its first status to its end status); without any (jobs given as
topics), the stretches where ``/<stage>/state`` shows the stage moving or following a profile.
For each job:

- ``job_<n>_xy.png``: XY path of setpoint and encoder;
- ``job_<n>_error.png``: eq. 11 (the tracking error) against time, clamp switches marked;
- ``job_<n>_axes.png``: per axis, error, extender signal and clamp signal against time;

and the table (job, kind, duration, RMS and max of eq. 11 over the whole job, switches, result,
the stage's own RMS of a profile from its `/<stage>/state`) in ``index.html`` and
``jobs.csv``. Axis data come from ``/<axis>/samples`` (every control sample) when the bag has
them, else from ``/<axis>/state``. Eq. 11 pairs each x sample with the nearest-in-time y
sample (:class:`piezoworm_ros.core.planning.stage_plan.TrackingAccumulator`, as the stage does).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
import html
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np
from piezoworm_interfaces.msg import StageState
from piezoworm_ros.core.planning.stage_plan import TrackingAccumulator
from piezoworm_ros.core.units import format_length
from piezoworm_ros.lab.bag import ACTIONS, read_bag, RecordingError
from piezoworm_ros.ros.stamps import seconds

__all__ = ['AxisSeries', 'Job', 'default_report_dir', 'find_jobs', 'load_bag', 'write_report']

PAIR_TOLERANCE = 0.01  # s, as the stage's pair_tolerance default
_GOAL_STATUS = {4: 'succeeded', 5: 'canceled', 6: 'aborted'}
_ACTIVE_STAGE_MODES = (StageState.MODE_MOVING, StageState.MODE_PROFILE)


@dataclass
class AxisSeries:
    """One axis' samples in time order (s on the nodes' clock; m, V)."""

    source: str
    t: np.ndarray
    position: np.ndarray
    setpoint: np.ndarray
    error: np.ndarray
    extender: np.ndarray
    clamp: np.ndarray
    switches: np.ndarray  # times of clamp switches

    def window(self, t0: float, t1: float) -> AxisSeries:
        """Return the samples with ``t0 <= t <= t1``; switches in that window."""
        k = (self.t >= t0) & (self.t <= t1)
        sw = self.switches[(self.switches >= t0) & (self.switches <= t1)]
        return AxisSeries(self.source, self.t[k], self.position[k], self.setpoint[k],
                          self.error[k], self.extender[k], self.clamp[k], sw)


@dataclass
class Job:
    """One job of the stage: which action (or topic), its time window (s, nodes' clock)."""

    index: int
    kind: str
    start: float
    end: float
    result: str
    figures: dict = field(default_factory=dict)


@dataclass
class BagData:
    """What the report needs from a bag."""

    axes: dict[str, AxisSeries]
    stage_t: np.ndarray
    stage_mode: np.ndarray
    stage_rms: np.ndarray  # StageState.rms_error: the stage's RMS of the active/last profile
    statuses: dict[str, list[tuple[float, str, int]]]  # action -> (stamp, goal id, status)
    counts: dict[str, int]


def _series_from_samples(msgs) -> AxisSeries:
    t, cols, switches = [], defaultdict(list), []
    last_clamp = None
    for m in msgs:
        n = len(m.position)
        t0 = seconds(m.first_sample_time)
        t.append(t0 + m.sample_period * np.arange(n))
        for name in ('position', 'setpoint', 'error', 'extender_signal', 'clamp_signal'):
            cols[name].append(np.asarray(getattr(m, name), dtype=float))
        engaged = np.asarray(m.engaged_clamp, dtype=int)
        # a switch = a change of the engaged clamp between NC (0) and NU (1)
        settled = engaged[engaged != 2]
        times = t[-1][engaged != 2]
        if settled.size:
            if last_clamp is not None and settled[0] != last_clamp:
                switches.append(times[0])
            change = np.flatnonzero(np.diff(settled) != 0)
            switches.extend(times[change + 1])
            last_clamp = settled[-1]
    cat = (lambda xs: np.concatenate(xs) if xs else np.zeros(0))
    return AxisSeries('samples', cat(t), cat(cols['position']), cat(cols['setpoint']),
                      cat(cols['error']), cat(cols['extender_signal']), cat(cols['clamp_signal']),
                      np.asarray(switches, dtype=float))


def _series_from_states(msgs) -> AxisSeries:
    t = np.array([seconds(m.header.stamp) for m in msgs])
    count = np.array([m.switch_count for m in msgs], dtype=float)
    # one entry per switch: a state may count several since the previous one
    sw = np.repeat(t[1:], np.clip(np.diff(count), 0, None).astype(int)) if len(count) > 1 \
        else np.zeros(0)
    col = (lambda name: np.array([getattr(m, name) for m in msgs], dtype=float))
    return AxisSeries('state', t, col('position'), col('setpoint'), col('error'),
                      col('extender_signal'), col('clamp_signal'), sw)


def load_bag(path: str | os.PathLike, axes: Sequence[str] = ('x', 'y'),
             stage: str = 'stage') -> BagData:
    """Read the report's data from the bag at ``path`` (RecordingError if unreadable)."""
    samples, states = defaultdict(list), defaultdict(list)
    stage_t, stage_mode, stage_rms, counts = [], [], [], defaultdict(int)
    statuses: dict[str, list] = defaultdict(list)
    status_topics = {f'/{stage}/{a}/_action/status': a for a in ACTIONS}
    for topic, _, msg in read_bag(path):
        counts[topic] += 1
        parts = topic.strip('/').split('/')
        if len(parts) == 2 and parts[0] in axes and parts[1] == 'samples':
            samples[parts[0]].append(msg)
        elif len(parts) == 2 and parts[0] in axes and parts[1] == 'state':
            states[parts[0]].append(msg)
        elif topic == f'/{stage}/state':
            stage_t.append(seconds(msg.header.stamp))
            stage_mode.append(msg.mode)
            stage_rms.append(msg.rms_error)
        elif topic in status_topics:
            for st in msg.status_list:
                goal = bytes(st.goal_info.goal_id.uuid).hex()
                statuses[status_topics[topic]].append(
                    (seconds(st.goal_info.stamp), goal, int(st.status)))
    series = {}
    for a in axes:
        if samples[a]:
            samples[a].sort(key=lambda m: m.first_index)
            series[a] = _series_from_samples(samples[a])
        elif states[a]:
            series[a] = _series_from_states(states[a])
    return BagData(series, np.array(stage_t), np.array(stage_mode, dtype=int),
                   np.array(stage_rms), dict(statuses), dict(counts))


def find_jobs(data: BagData) -> list[Job]:
    """Find the jobs in the bag, in time order (see the module docstring)."""
    jobs = []
    for action, entries in data.statuses.items():
        by_goal: dict[str, dict] = {}
        for stamp, goal, status in entries:
            info = by_goal.setdefault(goal, {'start': stamp, 'status': status})
            info['status'] = max(info['status'], status) if status >= 4 else info['status']
        for goal, info in by_goal.items():
            jobs.append([info['start'], action, _GOAL_STATUS.get(info['status'], 'running')])
    # a goal's end: the stage's next return to rest after its start (or the next job's start)
    jobs.sort()
    out = []
    for k, (start, kind, result) in enumerate(jobs):
        end = _active_until(data, start)
        if k + 1 < len(jobs):
            end = min(end, jobs[k + 1][0])
        out.append(Job(len(out) + 1, kind, start, end, result))
    if not out:  # no goals: jobs given as topics, from the stage's mode
        active = np.isin(data.stage_mode, _ACTIVE_STAGE_MODES)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], active.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            kind = 'profile' if 3 in data.stage_mode[a:b] else 'move'
            out.append(Job(len(out) + 1, kind, data.stage_t[a], data.stage_t[b - 1], 'ended'))
    return out


def _active_until(data: BagData, start: float) -> float:
    """Stamp of the first stage state at rest after the stage was active from ``start``."""
    t, mode = data.stage_t, data.stage_mode
    after = t >= start
    active = after & np.isin(mode, _ACTIVE_STAGE_MODES)
    if not active.any():
        return float(t[after][0]) if after.any() else start
    first_active = np.flatnonzero(active)[0]
    rest = np.flatnonzero(~np.isin(mode, _ACTIVE_STAGE_MODES) & (np.arange(len(t)) > first_active))
    return float(t[rest[0]]) if rest.size else float(t[-1])


def tracking(x: AxisSeries, y: AxisSeries, t0: float, t1: float):
    """Return ``(times, eq. 11 errors, rms, max)`` of the x samples in [t0, t1] paired with y."""
    acc = TrackingAccumulator(2, t0, t1, PAIR_TOLERANCE, keep=True)
    i = j = 0
    # feed both axes in time order, as they would arrive
    while i < len(x.t) or j < len(y.t):
        if j >= len(y.t) or (i < len(x.t) and x.t[i] <= y.t[j]):
            acc.add(0, float(x.t[i]), float(x.error[i]))
            i += 1
        else:
            acc.add(1, float(y.t[j]), float(y.error[j]))
            j += 1
    acc.finish()
    return np.array(acc.times), np.array(acc.errors), acc.rms, acc.max_error


def _length_scale(values: np.ndarray) -> tuple[float, str]:
    span = float(np.max(np.abs(values))) if values.size else 0.0
    for scale, unit in ((1e3, 'mm'), (1e6, 'um'), (1e9, 'nm')):
        if span * scale >= 1.0:
            return scale, unit
    return 1e9, 'nm'


def _plot_job(out: Path, job: Job, data: BagData) -> list[str]:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    names = list(data.axes)
    win = {a: s.window(job.start, job.end) for a, s in data.axes.items()}
    files = []
    stem = f'job_{job.index:03d}'

    fig, ax = plt.subplots(figsize=(5.5, 5))
    if len(names) >= 2 and all(len(win[a].t) for a in names[:2]):
        xs, ys = win[names[0]], win[names[1]]
        k = np.clip(np.searchsorted(ys.t, xs.t), 0, len(ys.t) - 1)
        span = np.concatenate([xs.setpoint - xs.setpoint.mean(), ys.setpoint - ys.setpoint.mean()])
        scale, unit = _length_scale(np.concatenate([span, xs.setpoint, ys.setpoint]))
        ax.plot(xs.setpoint * scale, ys.setpoint[k] * scale, 'k--', lw=1, label='setpoint')
        ax.plot(xs.position * scale, ys.position[k] * scale, lw=0.8, label='encoder')
        ax.set_xlabel(f'{names[0]} ({unit})')
        ax.set_ylabel(f'{names[1]} ({unit})')
        ax.set_aspect('equal', adjustable='datalim')
        ax.legend()
    ax.set_title(f'job {job.index} ({job.kind}): XY path')
    fig.tight_layout()
    fig.savefig(out / f'{stem}_xy.png', dpi=100)
    plt.close(fig)
    files.append(f'{stem}_xy.png')

    fig, ax = plt.subplots(figsize=(9, 3.5))
    if len(names) >= 2:
        t, e, _, _ = tracking(win[names[0]], win[names[1]], job.start, job.end)
        if e.size:
            scale, unit = _length_scale(e)
            ax.plot(t - job.start, e * scale, lw=0.7, label='eq. 11')
            ax.set_ylabel(f'tracking error ({unit})')
        # switches as ticks along the bottom (one row per axis): a mm job has thousands
        for row, (a, color) in enumerate(zip(names, ('tab:red', 'tab:green'))):
            if win[a].switches.size:
                ax.vlines(win[a].switches - job.start, 0.01 + 0.06 * row, 0.06 + 0.06 * row,
                          transform=ax.get_xaxis_transform(), color=color, lw=0.5,
                          label=f'{a} clamp switches ({win[a].switches.size})')
        if ax.get_legend_handles_labels()[0]:   # a job without samples plots nothing
            ax.legend(loc='upper right', fontsize='small')
    ax.set_xlabel('time from the job start (s)')
    ax.set_title(f'job {job.index}: tracking error (eq. 11), clamp switches marked')
    fig.tight_layout()
    fig.savefig(out / f'{stem}_error.png', dpi=100)
    plt.close(fig)
    files.append(f'{stem}_error.png')

    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    scale, unit = _length_scale(np.concatenate([win[a].error for a in names] or [np.zeros(0)]))
    for a in names:
        s = win[a]
        axs[0].plot(s.t - job.start, s.error * scale, lw=0.6, label=a)
        axs[1].plot(s.t - job.start, s.extender, lw=0.6, label=a)
        axs[2].plot(s.t - job.start, s.clamp, lw=0.6, label=a)
    for axis, label in zip(axs, (f'error ({unit})', 'extender signal (V)', 'clamp signal (V)')):
        axis.set_ylabel(label)
        axis.legend(loc='upper right', fontsize='small')
    axs[-1].set_xlabel('time from the job start (s)')
    axs[0].set_title(f'job {job.index}: per-axis signals ({data.axes[names[0]].source})'
                     if names else f'job {job.index}')
    fig.tight_layout()
    fig.savefig(out / f'{stem}_axes.png', dpi=100)
    plt.close(fig)
    files.append(f'{stem}_axes.png')
    return files


def _fmt(value: float) -> str:
    return format_length(value) if math.isfinite(value) else '-'


def default_report_dir(bag: str | os.PathLike) -> Path:
    """``<bag>_report`` beside the bag."""
    bag = Path(bag)
    return bag.parent / f'{bag.name}_report'


def write_report(bag: str | os.PathLike, out: str | os.PathLike,
                 axes: Sequence[str] = ('x', 'y'), stage: str = 'stage') -> Path:
    """Write the report of ``bag`` into the folder ``out``; returns the path of index.html."""
    bag, out = Path(bag), Path(out)
    if not bag.exists():
        raise RecordingError(f'{bag}: no such bag')
    data = load_bag(bag, axes, stage)
    jobs = find_jobs(data)
    out.mkdir(parents=True, exist_ok=True)
    rows, sections = [], []
    names = list(data.axes)
    for job in jobs:
        rms = mx = math.nan
        if len(names) >= 2:
            _, e, rms, mx = tracking(data.axes[names[0]], data.axes[names[1]], job.start,
                                     job.end)
            if not e.size:
                rms = mx = math.nan
        switches = '/'.join(str(len(data.axes[a].window(job.start, job.end).switches))
                            for a in names)
        # the stage's own figure (StageState.rms_error at the job's end): the profile's
        # first to last point only, where the RMS above covers the whole job
        at_end = np.flatnonzero(data.stage_t <= job.end)
        stage_rms = (float(data.stage_rms[at_end[-1]])
                     if job.kind != 'move_to' and at_end.size else math.nan)
        job.figures = {'rms': rms, 'max': mx, 'switches': switches, 'stage_rms': stage_rms}
        files = _plot_job(out, job, data)
        rows.append((job.index, job.kind, job.end - job.start, rms, mx, switches, job.result,
                     stage_rms))
        images = ''.join(f'<img src="{html.escape(f)}" alt="{html.escape(f)}">' for f in files)
        sections.append(f'<h2 id="job{job.index}">job {job.index}: {html.escape(job.kind)}, '
                        f'{html.escape(job.result)}</h2>\n<div>{images}</div>')
    with open(out / 'jobs.csv', 'w') as f:
        f.write('job,kind,duration_s,rms_m,max_m,switches,result,stage_rms_m\n')
        for r in rows:
            f.write(f'{r[0]},{r[1]},{r[2]:.6g},{r[3]:.6g},{r[4]:.6g},{r[5]},{r[6]},{r[7]:.6g}\n')
    table = '\n'.join(
        f'<tr><td><a href="#job{r[0]}">{r[0]}</a></td><td>{html.escape(r[1])}</td>'
        f'<td>{r[2]:.3f} s</td><td>{_fmt(r[3])}</td><td>{_fmt(r[4])}</td>'
        f'<td>{r[5]}</td><td>{html.escape(r[6])}</td><td>{_fmt(r[7])}</td></tr>' for r in rows)
    sources = ', '.join(f'{a}: /{a}/{s.source}' for a, s in data.axes.items()) or 'none'
    counts = ', '.join(f'{html.escape(t)} {n}' for t, n in sorted(data.counts.items()))
    page = f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>piezoworm report: {html.escape(bag.name)}</title>
<style>body{{font-family:sans-serif;margin:1em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #999;padding:2px 8px;text-align:right}} img{{max-width:100%}}</style>
</head><body>
<h1>piezoworm report: {html.escape(str(bag))}</h1>
<p>{len(jobs)} jobs; axis data from {html.escape(sources)}. Messages: {counts}.
Table also in <a href="jobs.csv">jobs.csv</a>. RMS and max: eq. 11 over the whole job
(approach and dwell included); stage's RMS: the stage's figure over the profile's points.</p>
<table><tr><th>job</th><th>kind</th><th>duration</th><th>RMS (eq. 11)</th><th>max</th>
<th>switches {'/'.join(names)}</th><th>result</th><th>stage's RMS</th></tr>
{table}
</table>
{''.join(sections)}
</body></html>
"""
    index = out / 'index.html'
    index.write_text(page)
    return index
