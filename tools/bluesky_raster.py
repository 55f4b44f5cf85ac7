#!/usr/bin/env python3
"""
docs/bluesky.md's example: a raster over a simulated spot, its table and its plot.

Runs the example plan of docs/bluesky.md (a snaking grid scan of a SpotDetector over the
stage, under the RunEngine) and prints the scan's table in markdown; with ``--plot`` it also
draws the detector's map (PNG). Against a running stage (``piezoworm up``), or with
``--start-nodes`` against x, y and stage nodes it starts itself (launch-free, simulated):

    source env.sh && python tools/bluesky_raster.py --start-nodes --plot docs/bluesky_raster.png
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import tempfile

REPO = Path(__file__).resolve().parents[1]


def raster(points: int = 7, extent: float = 60e-6, width: float = 15e-6):
    """
    Run the raster; return its events' rows (seq, x, y, intensity; m) and the spot centre.

    A ``points`` x ``points`` snaking grid of ``extent`` m around where the stage holds, a
    Gaussian spot of ``width`` m a little off its centre.
    """
    from bluesky import RunEngine
    import bluesky.plan_stubs as bps
    import bluesky.plans as bp
    from ophyd_async.core import init_devices
    from piezoworm_ros.bluesky import SpotDetector, Stage

    RE = RunEngine({})
    events = []
    RE.subscribe(lambda name, doc: events.append(doc['data']) if name == 'event' else None)
    with init_devices():
        stage = Stage()
    try:
        x0 = stage.link.setpoint(stage.x.axis)
        y0 = stage.link.setpoint(stage.y.axis)
        centre = (x0 + 0.1 * extent, y0 - 0.15 * extent)
        with init_devices():
            spot = SpotDetector(stage, *centre, width=width)
        half = extent / 2.0
        RE(bp.grid_scan([spot], stage.y, y0 - half, y0 + half, points,
                        stage.x, x0 - half, x0 + half, points, snake_axes=True))
        RE(bps.mv(stage, (x0, y0)))   # back where it started, both axes in one move
    finally:
        stage.close()
    rows = [(k + 1, e['stage-x'], e['stage-y'], e['spot-intensity'])
            for k, e in enumerate(events[:points * points])]
    return rows, centre


def table(rows, centre) -> str:
    """Return the rows as a markdown table, positions in um from the spot's centre."""
    lines = ['| event | x - x_spot (um) | y - y_spot (um) | intensity |',
             '| ---: | ---: | ---: | ---: |']
    for seq, x, y, intensity in rows:
        lines.append(f'| {seq} | {(x - centre[0]) * 1e6:.3f} | {(y - centre[1]) * 1e6:.3f} '
                     f'| {intensity:.4f} |')
    return '\n'.join(lines)


def plot(rows, centre, path: Path) -> None:
    """Draw the intensity at each readback and the path between them."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    import numpy as np

    xs = np.array([(r[1] - centre[0]) * 1e6 for r in rows])
    ys = np.array([(r[2] - centre[1]) * 1e6 for r in rows])
    values = np.array([r[3] for r in rows])
    fig, ax = plt.subplots(figsize=(5.0, 4.2), dpi=100)
    ax.plot(xs, ys, color='0.7', lw=0.8, zorder=1)
    dots = ax.scatter(xs, ys, c=values, s=140, cmap='viridis', zorder=2)
    fig.colorbar(dots, ax=ax, label='spot intensity')
    ax.set_xlabel('x readback - spot centre (um)')
    ax.set_ylabel('y readback - spot centre (um)')
    ax.set_title('grid_scan, snaking: a simulated spot')
    ax.set_aspect('equal')
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    """Run the example; print its table (and draw its plot)."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--start-nodes', action='store_true',
                        help='start x, y and stage (simulated) for the run')
    parser.add_argument('--plot', type=Path, help='write the map to this PNG')
    parser.add_argument('--points', type=int, default=7, help='points per side (7)')
    args = parser.parse_args(argv)
    nodes = None
    if args.start_nodes:
        from piezoworm_ros.lab.launch_free import stage_node_set
        # 180 s: the first start after a change of the core compiles the simulation (numba)
        nodes = stage_node_set(REPO / 'config' / 'stage.yaml',
                               log_dir=Path(tempfile.mkdtemp(prefix='bluesky_raster_')),
                               ready_timeout=180.0)
    try:
        if nodes is not None:
            nodes.start()   # inside the try: a node that never got ready is stopped too
        rows, centre = raster(args.points)
    finally:
        if nodes is not None:
            nodes.stop()
    print(table(rows, centre))
    if args.plot:
        plot(rows, centre, args.plot)
        print(f'plot: {args.plot}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
