"""
``piezoworm_bench``: the paper's tests, run on the simulated stage, beside the paper's figures.

Tests (defaults: Table I plant, the paper's composite controller, 10 kHz):

- ``plant_tf``: eq. (9) rebuilt from the plant parameters (ZOH, slide rigid on the NU clamp).
- ``step_1um``: a 1 um step at t = 10 ms, five noise seeds (medians, and the worst seed).
  Overshoot, settling time into +-10 nm and the
  steady-state error (mean |error| over the last 10 % of the run) use the **true** slide
  position: the encoder noise alone makes the measured error leave +-10 nm at times.
- ``step_100um``: a 100 um step, five times with noise seeds 0..4; the true final slide
  position of each run, their spread (max - min) and the clamp switches of each run.
- ``sine_1hz_20um``: a 1 Hz sine of 20 um peak amplitude (40 um peak-to-peak, see
  :mod:`~piezoworm_ros.core.planning.paper_profiles`), 2 s. Peak measured error (reference -
  encoder, what the paper plots) within 10 ms after a clamp switch and elsewhere, and the
  same for the true error.
- ``regimes``: the two-axis circle of
  :func:`~piezoworm_ros.core.planning.paper_profiles.regime_profile` at
  the nm, um and mm scales; RMS of eq. (11) over the profile using the measured error (as
  the paper measured), the same for the true error, the extent and the clamp switches of
  both axes.
- ``realtime_factor``: simulated seconds per wall-clock second of one axis.

``--model ideal|lab|both`` picks the plant (:mod:`piezoworm_ros.core.model.lab_model`): ``ideal``
(the default, the paper's lumped model), ``lab`` (with the rig's error sources) or both.
``--controller`` picks the controllers: the paper's (figures at the top level), the
improved one (under ``improved``) and the switching-aware one (under ``switching_aware``);
by default all three run. ``--json`` prints one JSON object (SI units) instead of the
table: one model's figures at the top level, or ``{"ideal": {...}, "lab": {...}}`` for
``--model both``. ``--plot DIR`` also writes PNG figures (of the first model, plus the sine
with its switching instants per controller on ``lab``); ``--quick`` shortens the runs
(shorter holds after the steps, a 1 s sine, the mm regime over its first 4 s only, a 1 s
speed measurement).
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import sys
import time as _time
from typing import Any, Sequence

import numpy as np
from piezoworm_ros.core import simulation
from piezoworm_ros.core.control.controller import improved_parameters, switching_aware_parameters
from piezoworm_ros.core.control.ilc import ReferenceLearning
from piezoworm_ros.core.control.linearise import dc_gain, discrete_plant_tf
from piezoworm_ros.core.control.metrics import (peak_errors_at_and_between_switches, rms,
                                                step_metrics, tracking_error)
from piezoworm_ros.core.model.lab_model import model_parameters, MODELS
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.model.plant import PiezowormPlant
from piezoworm_ros.core.model.reference_model import replay
from piezoworm_ros.core.planning.paper_profiles import (regime_duration, regime_profile,
                                                        sample_times, sine, step)
from piezoworm_ros.core.planning.planner import MoveLimits, plan_move
from piezoworm_ros.core.units import format_length

__all__ = ['BenchResult', 'main', 'run_benchmark', 'run_regime']

EQ9_NUM = (0.0, 0.282, 0.363, 0.315, 0.139)
EQ9_DEN = (1.0, -0.407, 0.436, 0.102, 0.544)

STEP_DELAY = 0.01  # s, reference holds at the start position before each step
SWITCH_WINDOW = 0.01  # s, error samples this long after a clamp switch count as "at" it
REGIMES = ('nm', 'um', 'mm')
SEEDS = (0, 1, 2, 3, 4)  # noise seeds of the repeated step tests
STEP_1UM_EXTENDER_SIGNAL = 4.0  # V, where the extender holds before the 1 um step
STEP_100UM_LIMITS = MoveLimits(max_velocity=1e-3, max_acceleration=0.1)
FINAL_WINDOW = 0.02  # s, the 100 um step's final position is the mean over this window

#: The paper's hardware figures (PAPER_NOTES "Results to reproduce"), SI units.
PAPER = {
    'step_1um_overshoot_m': 0.0,
    'step_1um_settle_time_s': 10e-3,
    'step_1um_steady_error_m': 10e-9,
    'step_100um_final_spread_m': 20e-9,  # +-10 nm
    'sine_peak_error_at_switches_m': 500e-9,
    'sine_peak_error_between_switches_m': 200e-9,
    'sine_simulated_switch_error_m': 375e-9,
    'encoder_noise_m': 20e-9,
    'nm_rms_m': 8e-9,
    'um_rms_m': 1.72e-6,
    'mm_rms_m': 1.85e-6,
}


@dataclass
class BenchResult:
    """Everything a benchmark run produced: the JSON summary and the traces for plotting."""

    summary: dict[str, Any]
    traces: dict[str, Any] = field(default_factory=dict)


def _switches(trace) -> int:
    counts = np.asarray(trace.switch_count)
    return int(counts[-1] - counts[0]) if counts.size else 0


def _run_plant_tf(params: AxisParameters) -> dict[str, Any]:
    num, den = discrete_plant_tf(params.plant, params.amplifier.gain, params.sample_time)
    return {'num': [float(v) for v in num], 'den': [float(v) for v in den],
            'dc_gain_m_per_v': dc_gain(num, den) * 1e-6}


def _run_step_1um(params: AxisParameters, quick: bool) -> tuple[dict[str, Any], Any]:
    # The regulator's first-sample kick is K * 1 um = 3.13 V: from the 5 V mid-range it
    # would touch the 8 V switching limit and switch clamps, while the paper's 1 um step
    # exercises the regulator alone. The stage therefore holds with the extender at 4 V.
    params = dataclasses.replace(params, supervisor=dataclasses.replace(
        params.supervisor, initial_extender_signal=STEP_1UM_EXTENDER_SIGNAL))
    duration = 0.06 if quick else 0.1
    metrics, measured, switches, traces = [], [], [], []
    for seed in SEEDS:
        sim = simulation.AxisSimulation(params, seed=seed)
        trace = sim.run(step(1e-6, duration, sim.sample_rate, delay=STEP_DELAY))
        metrics.append(step_metrics(trace.time, trace.position, 1e-6, step_time=STEP_DELAY,
                                    start_position=0.0))
        tail = max(1, int(0.1 * len(trace.time)))
        measured.append(float(np.mean(np.abs(trace.error[-tail:]))))
        switches.append(_switches(trace))
        traces.append(trace)
    # medians over the noise seeds (one seed's limit cycle can carry the slide just past
    # +-10 nm for a while); the worst seed is reported beside them
    return {'overshoot_m': float(np.median([m.overshoot_m for m in metrics])),
            'settle_time_s': float(np.median([m.settle_time_s for m in metrics])),
            'steady_error_m': float(np.median([m.steady_error_m for m in metrics])),
            'steady_measured_error_m': float(np.median(measured)),
            'worst_overshoot_m': float(max(m.overshoot_m for m in metrics)),
            'worst_settle_time_s': float(max(m.settle_time_s for m in metrics)),
            'seeds': len(SEEDS), 'switches': int(max(switches))}, traces[0]


def _run_step_100um(params: AxisParameters, quick: bool) -> tuple[dict[str, Any], list]:
    # A 100 um step is a command to move: it runs through the planner as the axis node
    # runs it (the raw step makes the paper's supervisor slam the extender from limit to
    # limit every sample). The final position is the mean true position over the last
    # FINAL_WINDOW of the run (the slide jitters by a few nm with the encoder noise).
    move = plan_move(0.0, 100e-6, STEP_100UM_LIMITS, start_time=STEP_DELAY)
    duration = move.end_time + (0.05 if quick else 0.1)
    finals, switches, traces = [], [], []
    for seed in SEEDS:
        sim = simulation.AxisSimulation(params, seed=seed)
        reference = move.sample(sample_times(duration, sim.sample_rate))[0]
        trace = sim.run(reference)
        tail = int(round(FINAL_WINDOW * sim.sample_rate))
        finals.append(float(np.mean(trace.position[-tail:])))
        switches.append(_switches(trace))
        traces.append(trace)
    m = step_metrics(traces[0].time, traces[0].position, 100e-6, step_time=STEP_DELAY,
                     start_position=0.0)
    return {'velocity_m_per_s': STEP_100UM_LIMITS.max_velocity,
            'final_positions_m': finals,
            'final_spread_m': float(max(finals) - min(finals)),
            'final_error_max_m': float(max(abs(f - 100e-6) for f in finals)),
            'switches': int(switches[0]), 'switches_per_run': switches,
            'settle_time_s': m.settle_time_s}, traces


def _run_sine(params: AxisParameters, quick: bool) -> tuple[dict[str, Any], Any]:
    sim = simulation.AxisSimulation(params, seed=0)
    duration = 1.0 if quick else 2.0
    trace = sim.run(sine(20e-6, 1.0, duration, sim.sample_rate))
    at, between = peak_errors_at_and_between_switches(trace.time, trace.error,
                                                      trace.switch_count, SWITCH_WINDOW)
    at_true, between_true = peak_errors_at_and_between_switches(
        trace.time, trace.true_error, trace.switch_count, SWITCH_WINDOW)
    return {'peak_error_m': max(at, between), 'peak_error_at_switches_m': at,
            'peak_error_between_switches_m': between,
            'peak_true_error_at_switches_m': at_true,
            'peak_true_error_between_switches_m': between_true,
            'rms_error_m': rms(trace.error), 'switches': _switches(trace)}, trace


def run_regime(params: AxisParameters, scale: str, quick: bool) -> tuple[dict[str, Any], Any]:
    """
    Run one regime profile on the in-process stage; return (figures, (trace_x, trace_y)).

    The figures are the ones ``piezoworm_bench`` reports (RMS of eq. 11 over the measured
    error, its true-position twin, extent, switches); the demo compares the ROS path to them.
    """
    sim = simulation.StageSimulation(params, params, seed=0)
    t, x, y = regime_profile(scale, params.sample_rate)
    extent = float(max(np.ptp(x), np.ptp(y)))
    if quick and scale == 'mm':
        keep = int(round(4.0 * params.sample_rate))  # first 4 s of 20 s
        t, x, y = t[:keep], x[:keep], y[:keep]
    trace_x, trace_y = sim.run(x, y)
    measured = tracking_error(trace_x.error, trace_y.error)
    true = tracking_error(trace_x.true_error, trace_y.true_error)
    noise = np.concatenate([np.asarray(trace_x.measured) - trace_x.position,
                            np.asarray(trace_y.measured) - trace_y.position])
    return {'rms_error_m': rms(measured), 'rms_true_error_m': rms(true),
            'peak_error_m': float(np.max(measured)),
            'extent_m': extent,
            'duration_s': float(t[-1] - t[0]),
            'full_duration_s': regime_duration(scale),
            'switches': _switches(trace_x) + _switches(trace_y),
            'switches_x': _switches(trace_x), 'switches_y': _switches(trace_y),
            'encoder_noise_3sigma_m': 3.0 * float(np.std(noise))}, (trace_x, trace_y)


ILC_PASSES = 12  # repetitions of the um circle under iterative learning control
#: The learning law of the bench's ILC: gain, Q filter cut-off (Hz), look-ahead (samples)
#: and the passes whose median error is learnt
#: (:class:`~piezoworm_ros.core.control.ilc.ReferenceLearning`).
ILC_SETTINGS = {'gain': 0.5, 'cutoff': 50.0, 'lead': 2, 'memory': 3}


def run_ilc(params: AxisParameters, scale: str = 'um',
            passes: int = ILC_PASSES) -> dict[str, Any]:
    """
    Repeat one regime circle under reference-adjusting ILC; the RMS of each pass.

    Every pass runs the whole circle (it starts and ends at rest at its start point) on
    the same stage, continuing from the previous pass; after each pass each axis' learner
    (:class:`~piezoworm_ros.core.control.ilc.ReferenceLearning`, :data:`ILC_SETTINGS`) updates the
    next reference from the encoder readings. Pass 1 is the controller without learning.
    The same number of passes without learning, on a stage of its own with the same seed,
    gives the floor the learning cannot go below: ``non_repeatable_rms_m`` is the RMS
    (eq. 11) of those passes' errors about their mean error, the part of the error that
    differs from pass to pass.
    """
    _, x, y = regime_profile(scale, params.sample_rate)

    def repeat(learn: bool) -> tuple[list[float], np.ndarray, np.ndarray]:
        sim = simulation.StageSimulation(params, params, seed=0)
        learn_x = ReferenceLearning(x, params.sample_rate, **ILC_SETTINGS)
        learn_y = ReferenceLearning(y, params.sample_rate, **ILC_SETTINGS)
        errors, ex, ey = [], [], []
        for _ in range(passes):
            trace_x, trace_y = sim.run(learn_x.reference, learn_y.reference)
            ex.append(x - trace_x.measured)
            ey.append(y - trace_y.measured)
            errors.append(rms(tracking_error(ex[-1], ey[-1])))
            if learn:
                learn_x.update(trace_x.measured)
                learn_y.update(trace_y.measured)
        return errors, np.asarray(ex), np.asarray(ey)

    learnt, _, _ = repeat(True)
    plain, ex, ey = repeat(False)
    spread = [rms(tracking_error(a, b))
              for a, b in zip(ex - ex.mean(axis=0), ey - ey.mean(axis=0))]
    return {'scale': scale, 'passes': passes, 'rms_error_m': learnt,
            'rms_error_no_learning_m': plain,
            'non_repeatable_rms_m': rms(np.asarray(spread)),
            'settings': dict(ILC_SETTINGS)}


def reference_integration(params: AxisParameters, samples: int = 300) -> dict[str, Any]:
    """
    Fast integrator against the ``solve_ivp`` reference, on recorded control signals.

    The first ``samples`` samples of the 100 um move and of the 1 Hz sine (each with clamp
    switches and slip) are run closed loop; their extender and clamp signals are then
    replayed open loop through both integrators from the same initial state. Returns the
    RMS and maximum difference of slide position (m) and the switches covered.
    """
    move = plan_move(0.0, 100e-6, STEP_100UM_LIMITS, start_time=STEP_DELAY)
    rate = params.sample_rate
    duration = samples / rate
    cases = {'step_100um': move.sample(sample_times(duration, rate))[0],
             'sine_1hz_20um': sine(20e-6, 1.0, duration, rate)}
    out: dict[str, Any] = {}
    for name, reference in cases.items():
        sim = simulation.AxisSimulation(params, seed=0)
        start = PiezowormPlant(params.plant, params.amplifier, params.sample_time)
        start.state[:], start.contact[:] = sim.plant.state, sim.plant.contact
        trace = sim.run(reference)
        fast, ref = replay(params.plant, params.amplifier, params.sample_time, start,
                           trace.extender_signal, trace.clamp_signal)
        diff = fast - ref
        out[name] = {'rms_difference_m': rms(diff),
                     'max_difference_m': float(np.max(np.abs(diff))),
                     'samples': int(len(reference)), 'switches': _switches(trace),
                     'travel_m': float(np.ptp(ref))}
    return out


def run_benchmark(params: AxisParameters | None = None, quick: bool = False,
                  keep_traces: bool = False) -> BenchResult:
    """
    Run every test of the benchmark.

    Parameters
    ----------
    params : AxisParameters, optional
        Axis parameters (both axes of the stage use them); defaults to the paper's.
    quick : bool, optional
        Shorter runs (see the module docstring).
    keep_traces : bool, optional
        Keep the simulation traces in the result (for plotting).

    Returns
    -------
    BenchResult
        ``summary`` holds the JSON object (SI units); ``traces`` the traces if kept.

    """
    params = AxisParameters() if params is None else params
    summary: dict[str, Any] = {'plant_tf': _run_plant_tf(params)}
    traces: dict[str, Any] = {}

    summary['step_1um'], traces['step_1um'] = _run_step_1um(params, quick)
    summary['step_100um'], traces['step_100um'] = _run_step_100um(params, quick)
    summary['sine_1hz_20um'], traces['sine_1hz_20um'] = _run_sine(params, quick)
    summary['regimes'] = {}
    for scale in REGIMES:
        summary['regimes'][scale], traces[f'regime_{scale}'] = run_regime(params, scale, quick)
    summary['realtime_factor'], summary['realtime_factor_cpu'] = realtime_factors(params, quick)
    summary['quick'] = bool(quick)
    return BenchResult(summary, traces if keep_traces else {})


def realtime_factors(params: AxisParameters | None = None,
                     quick: bool = False) -> tuple[float, float]:
    """
    Return one axis' realtime factor on the wall clock and on its own CPU time.

    Both :func:`~piezoworm_ros.core.simulation.measure_realtime_factor` medians (1 s of
    simulation with ``quick``, else 2 s), as the bench reports them.
    """
    seconds = 1.0 if quick else 2.0
    return (float(simulation.measure_realtime_factor(params, seconds=seconds)),
            float(simulation.measure_realtime_factor(params, seconds=seconds,
                                                     clock=_time.thread_time)))


def _fmt_time(value: float) -> str:
    if not math.isfinite(value):
        return 'not settled'
    return f'{value * 1e3:.3g} ms'


def format_table(summary: dict[str, Any], improved: dict[str, Any] | None = None,
                 switching_aware: dict[str, Any] | None = None, model: str = '') -> str:
    """
    Render the summary as a plain-text table: test, our figures, the paper's figure.

    Parameters
    ----------
    summary : dict
        The ``summary`` of a :class:`BenchResult` (the paper's controller).
    improved, switching_aware : dict, optional
        The summaries of the same tests with the improved and the switching-aware
        controller: a column each.
    model : str, optional
        The plant model's name, for the column headers.

    Returns
    -------
    str
        The table, one row per test, units in the cells.

    """
    where = f'{model} model' if model else 'simulation'
    columns = [(f'{where}, paper controller', summary)]
    if improved is not None:
        columns.append((f'{where}, improved', improved))
    if switching_aware is not None:
        columns.append((f'{where}, switching-aware', switching_aware))
    per_column = [_rows(col) for _, col in columns]
    rows = [(label, *(r[i][1] for r in per_column), paper)
            for i, (label, _, paper) in enumerate(per_column[0])]
    headers: tuple[str, ...] = ('test', *(name for name, _ in columns), 'paper (hardware)')
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = '  '.join('-' * w for w in widths)
    out = ['  '.join(h.ljust(w) for h, w in zip(headers, widths)), line]
    out += ['  '.join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    if summary.get('quick'):
        out.append('(--quick: shortened runs)')
    return '\n'.join(out)


def _rows(summary: dict[str, Any]) -> list[tuple[str, str, str]]:
    """One (test, our figure, paper figure) row per test of a summary."""
    tf = summary['plant_tf']
    dev = max(max(abs(a - b) for a, b in zip(tf['num'], EQ9_NUM)),
              max(abs(a - b) for a, b in zip(tf['den'], EQ9_DEN)))
    s1, s100 = summary['step_1um'], summary['step_100um']
    sn, rg = summary['sine_1hz_20um'], summary['regimes']
    rows = [
        ('eq. 9 numerator (z^-1..z^-4)', ' '.join(f'{v:.3f}' for v in tf['num'][1:]),
         ' '.join(f'{v:.3f}' for v in EQ9_NUM[1:])),
        ('eq. 9 denominator (z^-1..z^-4)', ' '.join(f'{v:+.3f}' for v in tf['den'][1:]),
         ' '.join(f'{v:+.3f}' for v in EQ9_DEN[1:])),
        ('eq. 9 largest coefficient deviation', f'{dev:.4f}', '0'),
        ('plant DC gain', f'{tf["dc_gain_m_per_v"] * 1e6:.3f} um/V', '0.656 um/V'),
        ('1 um step x5: overshoot, median (worst)',
         f"{format_length(s1['overshoot_m'])} ({format_length(s1['worst_overshoot_m'])})", 'none'),
        ('1 um step x5: settling into +-10 nm, median (worst)',
         f"{_fmt_time(s1['settle_time_s'])} ({_fmt_time(s1['worst_settle_time_s'])})",
         'about 10 ms'),
        ('1 um step: steady-state error, true', format_length(s1['steady_error_m']),
         '+-10 nm (encoder)'),
        ('1 um step: steady-state error, encoder', format_length(s1['steady_measured_error_m']),
         '+-10 nm (encoder)'),
        ('100 um step x5: final spread (max-min)', format_length(s100['final_spread_m']),
         '+-10 nm (20 nm)'),
        ('100 um step x5: worst final error', format_length(s100['final_error_max_m']), '-'),
        ('100 um step: clamp switches per run',
         ', '.join(str(n) for n in s100['switches_per_run']), 'both controllers active'),
        ('1 Hz 20 um sine: peak error at switches', format_length(sn['peak_error_at_switches_m']),
         '+-500 nm'),
        ('1 Hz 20 um sine: peak error between switches',
         format_length(sn['peak_error_between_switches_m']), '+-200 nm'),
        ('1 Hz 20 um sine: peak true error at switches',
         format_length(sn['peak_true_error_at_switches_m']), '375 nm (their simulation)'),
        ('1 Hz 20 um sine: clamp switches', str(sn['switches']), '-'),
        ('encoder noise (3 sigma, nm regime)',
         format_length(rg['nm']['encoder_noise_3sigma_m']), '+-20 nm'),
    ]
    for scale in REGIMES:
        r = rg[scale]
        partial = '' if r['duration_s'] >= r['full_duration_s'] - 1e-9 else ' (partial)'
        rows.append((f'{scale} regime, {format_length(r["extent_m"])} circle in '
                     f'{r["duration_s"]:.3g} s{partial}: RMS eq. 11',
                     f'{format_length(r["rms_error_m"])} ({r["switches"]} switches)',
                     format_length(PAPER[f'{scale}_rms_m'])))
    rows.append(('realtime factor, one axis (wall clock, median)',
                 f'{summary["realtime_factor"]:.1f} x', '>= 100 x (issue)'))
    rows.append(('realtime factor, one axis (own CPU time, median)',
                 f'{summary["realtime_factor_cpu"]:.1f} x', '>= 100 x (issue)'))
    return rows


def write_plots(result: BenchResult, directory: str | Path) -> list[Path]:
    """
    Write PNG figures like the paper's Figs. 8-10 and 12-14.

    Parameters
    ----------
    result : BenchResult
        A benchmark result with traces kept.
    directory : str or Path
        Output directory (created if missing).

    Returns
    -------
    list of Path
        The files written.

    """
    # matplotlib only when figures are asked for: the bench without --plot never loads it
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    figures = [('step_1um.png', _plot_step_1um(plt, result.traces['step_1um'])),
               ('step_100um.png', _plot_steps_100um(plt, result.traces['step_100um'])),
               ('sine_1hz_20um.png', _plot_sine(plt, result.traces['sine_1hz_20um']))]
    figures += [(f'regime_{scale}.png',
                 _plot_regime(plt, scale, *result.traces[f'regime_{scale}']))
                for scale in REGIMES]
    written: list[Path] = []
    for name, fig in figures:
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def _plot_step_1um(plt, tr):
    """Plot the 1 um closed-loop step (cf. Fig. 8): position and error."""
    um, nm, ms = 1e6, 1e9, 1e3
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    ax1.plot(tr.time * ms, tr.reference * um, 'k--', label='reference')
    ax1.plot(tr.time * ms, tr.measured * um, lw=0.8, label='encoder')
    ax1.plot(tr.time * ms, tr.position * um, lw=1.2, label='true position')
    ax1.set_ylabel('position (um)')
    ax1.legend()
    ax1.set_title('1 um closed-loop step (cf. Fig. 8)')
    ax2.plot(tr.time * ms, tr.true_error * nm, label='true error')
    ax2.plot(tr.time * ms, tr.error * nm, lw=0.6, alpha=0.6, label='measured error')
    for b in (-10, 10):
        ax2.axhline(b, color='grey', ls=':')
    ax2.set_ylim(-100, 100)
    ax2.set_xlabel('time (ms)')
    ax2.set_ylabel('error (nm)')
    ax2.legend()
    return fig


def _plot_steps_100um(plt, traces):
    """Plot the five 100 um steps (cf. Fig. 9): positions and true errors."""
    um, nm, ms = 1e6, 1e9, 1e3
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    for seed, tr in zip(SEEDS, traces):
        ax1.plot(tr.time * ms, tr.position * um, lw=1, label=f'seed {seed}')
        ax2.plot(tr.time * ms, tr.true_error * nm, lw=0.8)
    ax1.plot(tr.time * ms, tr.reference * um, 'k--', lw=0.8, label='reference')
    ax1.set_ylabel('position (um)')
    ax1.legend()
    ax1.set_title('Five 100 um steps (cf. Fig. 9)')
    ax2.set_ylim(-100, 100)
    ax2.set_xlabel('time (ms)')
    ax2.set_ylabel('true error (nm)')
    return fig


def _plot_sine(plt, tr):
    """Plot the 1 Hz, 20 um sine (cf. Fig. 10): position, errors and the clamp switches."""
    um, nm = 1e6, 1e9
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    ax1.plot(tr.time, tr.reference * um, 'k--', label='reference')
    ax1.plot(tr.time, tr.measured * um, lw=0.8, label='encoder')
    ax1.set_ylabel('position (um)')
    ax1.legend()
    ax1.set_title('1 Hz, 20 um sine (cf. Fig. 10)')
    ax2.plot(tr.time, tr.error * nm, lw=0.6, label='measured error')
    ax2.plot(tr.time, tr.true_error * nm, lw=0.8, label='true error')
    switch_at = tr.time[np.flatnonzero(np.diff(tr.switch_count) > 0) + 1]
    ax2.plot(switch_at, np.zeros_like(switch_at), 'k|', ms=8, label='clamp switch')
    ax2.set_xlabel('time (s)')
    ax2.set_ylabel('error (nm)')
    ax2.legend(loc='upper right')
    return fig


def _plot_regime(plt, scale, tx, ty):
    """Plot one regime circle: the XY path and the tracking error of eq. 11."""
    um, nm, ms = 1e6, 1e9, 1e3
    unit, label = (nm, 'nm') if scale == 'nm' else ((um, 'um') if scale == 'um'
                                                    else (ms, 'mm'))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.8))
    ax1.plot(tx.reference * unit, ty.reference * unit, 'k--', label='reference')
    ax1.plot(tx.measured * unit, ty.measured * unit, lw=0.4, alpha=0.6, label='encoder')
    ax1.plot(tx.position * unit, ty.position * unit, lw=1.0, label='true position')
    ax1.set_aspect('equal', adjustable='datalim')
    ax1.set_xlabel(f'x ({label})')
    ax1.set_ylabel(f'y ({label})')
    ax1.legend()
    ax1.set_title(f'{scale} regime: XY path')
    err = tracking_error(tx.error, ty.error)
    scale_e, unit_e = (nm, 'nm') if scale == 'nm' else (um, 'um')
    ax2.plot(tx.time, err * scale_e, lw=0.6)
    ax2.axhline(rms(err) * scale_e, color='r', ls='--', label=f'RMS {rms(err) * scale_e:.3g} '
                f'{unit_e}')
    ax2.set_xlabel('time (s)')
    ax2.set_ylabel(f'tracking error, eq. 11 ({unit_e})')
    ax2.legend()
    ax2.set_title(f'{scale} regime: tracking error')
    return fig


def _finite_json(value: Any) -> Any:
    """Replace non-finite floats (an unsettled step) by None so the output is valid JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_json(v) for v in value]
    return value


def build_parser() -> argparse.ArgumentParser:
    """Return the ``piezoworm_bench`` argument parser."""
    parser = argparse.ArgumentParser(
        prog='piezoworm_bench',
        description="Run the paper's tests on the simulated piezoworm stage and print our "
                    "figures beside the paper's.")
    parser.add_argument('--json', action='store_true',
                        help='print one JSON object (SI units) instead of the table')
    parser.add_argument('--plot', metavar='DIR', help='write PNG figures into DIR')
    parser.add_argument('--quick', action='store_true', help='shorter runs')
    parser.add_argument('--reference', action='store_true',
                        help='also check the fast integrator against a solve_ivp reference '
                             'integration (slow: about a minute)')
    parser.add_argument('--controller', choices=('paper', 'improved', 'switching_aware', 'both',
                                                 'all'), default='all',
                        help="controller(s) to test: the paper's composite controller, the "
                             'improved one (feedforward and a hold through clamp switches), '
                             'the switching-aware one (improved plus inverse-hysteresis '
                             'feedforward; both in piezoworm_ros.core.control.controller), '
                             "'both' (paper and improved) or "
                             "'all' (default; the JSON then has the improved figures under "
                             "'improved' and the switching-aware ones under "
                             "'switching_aware')")
    parser.add_argument('--model', choices=(*MODELS, 'both'), default='ideal',
                        help="plant model: 'ideal' (default, the paper's lumped model), "
                             "'lab' (with the rig's error sources, docs/lab_model.md) or "
                             "'both' (the JSON then nests them as {'ideal': ..., 'lab': ...})")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """
    Entry point of the ``piezoworm_bench`` console script.

    Parameters
    ----------
    argv : sequence of str, optional
        Command-line arguments without the program name; ``sys.argv[1:]`` if None.

    Returns
    -------
    int
        Exit status: 0 on success.

    """
    args = build_parser().parse_args(argv)
    started = _time.perf_counter()
    models = MODELS if args.model == 'both' else (args.model,)
    results = {model: run_models_controllers(model, args.controller, args.quick,
                                             keep_traces=bool(args.plot))
               for model in models}
    if args.reference:
        results[models[0]][0].summary['reference_integration'] = reference_integration(
            model_parameters(models[0]))
    wall = _time.perf_counter() - started
    for result, _ in results.values():
        result.summary['wall_time_s'] = wall
    if args.plot:
        files = _write_all_plots(results, models[0], args.plot)
        if not args.json:
            print(f'wrote {len(files)} figures to {args.plot}', file=sys.stderr)
    if args.json:
        out = {m: r.summary for m, (r, _) in results.items()}
        print(json.dumps(_finite_json(out if args.model == 'both' else out[models[0]]),
                         allow_nan=False))
    else:
        for model, (result, _) in results.items():
            if args.model == 'both':
                print(f'== {model} model ==')
            _print_summary(result.summary, model if args.model != 'ideal' else '')
        print(f'(wall time {wall:.1f} s)')
    return 0


def _write_all_plots(results: dict, first_model: str, out_dir: str) -> list[str]:
    """Write the figures of ``results`` (by model) into ``out_dir``; the files written."""
    files = write_plots(results[first_model][0], out_dir)
    if 'lab' in results:
        files.append(write_switching_plot(results['lab'][1], out_dir))
        ilc = results['lab'][0].summary.get('switching_aware', {}).get('ilc_um')
        if ilc:
            files.append(write_ilc_plot(ilc, out_dir))
    return files


def _print_summary(summary: dict, model_label: str) -> None:
    """Print one model's table, its learning passes and its reference check."""
    print(format_table(summary, summary.get('improved'), summary.get('switching_aware'),
                       model_label))
    ilc = summary.get('switching_aware', {}).get('ilc_um')
    if ilc:
        print('switching-aware + ILC, um circle repeated: RMS eq. 11 per pass ' +
              ', '.join(format_length(v) for v in ilc['rms_error_m']))
        print('  the same passes without learning: ' +
              ', '.join(format_length(v) for v in ilc['rms_error_no_learning_m']) +
              f"; their non-repeatable part {format_length(ilc['non_repeatable_rms_m'])}")
    for name, r in summary.get('reference_integration', {}).items():
        print(f'fast vs solve_ivp reference, {name} ({r["samples"]} samples, '
              f'{r["switches"]} switches, {format_length(r["travel_m"])} travel): '
              f'RMS {format_length(r["rms_difference_m"])}, '
              f'max {format_length(r["max_difference_m"])}')


def run_models_controllers(model: str, controllers: str, quick: bool,
                           keep_traces: bool = False) -> tuple[BenchResult, dict[str, Any]]:
    """
    Run the benchmark on one plant model for the chosen controllers.

    Returns the result of the first controller (the others' summaries nested under
    ``improved`` and ``switching_aware``, as ``piezoworm_bench`` prints them) and the sine
    trace of each controller that ran, by controller name.
    """
    paper_params = model_parameters(model)
    chosen = {'paper': ('paper',), 'improved': ('improved',),
              'switching_aware': ('switching_aware',), 'both': ('paper', 'improved'),
              'all': ('paper', 'improved', 'switching_aware')}[controllers]
    params = {'paper': paper_params, 'improved': improved_parameters(paper_params),
              'switching_aware': switching_aware_parameters(paper_params)}
    first: BenchResult | None = None
    sines: dict[str, Any] = {}
    for name in chosen:
        result = run_benchmark(params[name], quick=quick, keep_traces=True)
        sines[name] = result.traces['sine_1hz_20um']
        if name == 'switching_aware':
            result.summary['ilc_um'] = run_ilc(params[name], 'um',
                                               ILC_PASSES // 3 if quick else ILC_PASSES)
        if not keep_traces:
            result.traces = {}
        result.summary['controller'] = name
        if first is None:
            first = result
        else:
            first.summary[name] = result.summary
    assert first is not None
    return first, sines


def write_ilc_plot(ilc: dict[str, Any], directory: str | Path) -> Path:
    """Plot the ILC convergence curve: RMS of eq. 11 per repetition of the circle (lab)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    passes = np.arange(1, len(ilc['rms_error_m']) + 1)
    ax.plot(passes, np.asarray(ilc['rms_error_m']) * 1e9, 'o-', label='with ILC')
    if 'rms_error_no_learning_m' in ilc:
        ax.plot(passes, np.asarray(ilc['rms_error_no_learning_m']) * 1e9, 's--', color='grey',
                label='without learning')
        ax.axhline(ilc['non_repeatable_rms_m'] * 1e9, color='k', lw=0.8,
                   label='non-repeatable part (floor)')
    ax.legend()
    ax.set_xlabel('repetition')
    ax.set_ylabel('RMS tracking error, eq. 11 (nm)')
    ax.set_title(f"lab model, switching-aware + ILC: {ilc['scale']} circle repeated")
    ax.set_ylim(bottom=0)
    path = out / 'ilc_convergence_lab.png'
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_switching_plot(sines: dict[str, Any], directory: str | Path) -> Path:
    """Plot the 1 Hz sine's error with its switching instants, one panel per controller (lab)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(len(sines), 1, sharex=True, figsize=(8, 2.6 * len(sines)),
                             squeeze=False)
    for ax, (name, tr) in zip(axes[:, 0], sines.items()):
        ax.plot(tr.time, tr.error * 1e9, lw=0.6, label='measured error')
        switch_at = tr.time[np.flatnonzero(np.diff(tr.switch_count) > 0) + 1]
        for t in switch_at:
            ax.axvline(t, color='k', lw=0.4, alpha=0.4)
        ax.set_ylabel('error (nm)')
        ax.set_title(f'lab model, 1 Hz 20 um sine: {name} controller '
                     f'({len(switch_at)} switches, grey lines)')
    axes[-1, 0].set_xlabel('time (s)')
    path = out / 'sine_switching_lab.png'
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == '__main__':
    sys.exit(main())
