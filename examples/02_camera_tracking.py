"""The simulated camera and the rim tracker: colour, depth and tracked nodes, frame by frame.

The bag is raised under the coffee box; each column shows one frame: the colour image,
the depth image (one depth scale and one colour bar for the three frames), and a top view
of the simulator's true rim with the ``SPRTracker`` nodes estimated from that frame's
``rim_cloud``.

Run: ``python examples/02_camera_tracking.py [--out DIR]`` (default: a new temporary folder).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from soibag.frames import resample_ring
from soibag.objects import catalogue
from soibag.perception import rim_cloud
from soibag.sim import BagRimSim, SimDepthCamera
from soibag.spr_gmm import SPRTracker


def tracking_figure() -> Figure:
    """Raise the bag for 20 frames; the figure of frames 0, 10 and 20."""
    obj = catalogue()["coffee_box"]
    sim = BagRimSim(obj=obj, rng=0)
    camera = SimDepthCamera(sim, rng=0)
    tracker = SPRTracker(32)
    raise_step = np.r_[0, 0, 0.004, 0, 0, 0, 0, 0, 0.004, 0, 0, 0]
    shown = (0, 10, 20)
    frames = {}  # frame k -> (RGBDFrame, tracked nodes, true rim)
    for k in range(max(shown) + 1):
        frame = camera.capture()
        est = tracker.update(rim_cloud(frame))  # recentred on the tube axis
        if k in shown:
            frames[k] = (frame, est.nodes, resample_ring(sim.rim(), 2000))
        sim.step(raise_step)

    rows, cols = slice(140, 340), slice(200, 440)  # the crop around the bag
    crop = (199.5, 439.5, 339.5, 139.5)  # pixel coordinates of the crop's edges
    depths = {
        k: np.where(f.depth > 0, f.depth, np.nan)[rows, cols] for k, (f, _, _) in frames.items()
    }
    # one depth scale for every panel (outlier pixels would flatten it: 1st-99th percentile)
    lo, hi = np.nanpercentile(np.concatenate([d.ravel() for d in depths.values()]), [1, 99])
    norm = Normalize(vmin=lo, vmax=hi)
    fig = Figure(figsize=(4.2 * len(shown), 11), layout="constrained")
    axes = fig.subplots(3, len(shown), squeeze=False)
    for col, k in enumerate(shown):
        frame, nodes, truth = frames[k]
        err = np.linalg.norm(nodes[:, None] - truth[None], axis=2).min(axis=1)
        axes[0, col].imshow(frame.color[rows, cols], extent=crop)
        axes[0, col].set_title(f"frame {k}: colour (crop)")
        im = axes[1, col].imshow(depths[k], cmap="viridis", norm=norm, extent=crop)
        for row in (0, 1):
            axes[row, col].set_xlabel("u, image column (px)")
            axes[row, col].set_ylabel("v, image row (px)")
        axes[1, col].set_title(f"frame {k}: depth (crop)")
        ax = axes[2, col]
        ax.plot(truth[:, 0] * 100, truth[:, 1] * 100, color="tab:green", lw=1, label="true rim")
        ax.plot(
            nodes[:, 0] * 100, nodes[:, 1] * 100, "o", ms=3, color="tab:red", label="tracked nodes"
        )
        ax.plot(nodes[0, 0] * 100, nodes[0, 1] * 100, "s", ms=6, color="black", label="node 0")
        v = obj.bottom_vertices()
        ax.fill(v[:, 0] * 100, v[:, 1] * 100, color="tab:orange", alpha=0.4, label="box")
        ax.set_aspect("equal")
        ax.set_xlabel("x (cm)")
        ax.set_ylabel("y (cm)")
        ax.set_title(
            f"node-to-rim: median {np.median(err) * 100:.2f} cm, max {err.max() * 100:.2f} cm",
            fontsize=9,
        )
    # one colour bar for the row: the panels share its scale
    fig.colorbar(im, ax=axes[1, :], shrink=0.8, label="depth from the camera (m)")
    fig.legend(*axes[2, 0].get_legend_handles_labels(), loc="outside lower center", ncols=4)
    return fig


def main(out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "camera_tracking.png"
    tracking_figure().savefig(path, dpi=90)
    print(f"wrote {path}")
    return path


def out_dir(argv: list[str]) -> Path:
    """The figure folder: ``--out DIR`` (or a bare DIR), else a new temporary folder."""
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    p.add_argument("dir", nargs="?", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help="folder for the figures (default: a temp folder)")
    a = p.parse_args(argv)
    out: Path = a.out or a.dir or Path(tempfile.mkdtemp(prefix="soibag-"))
    return out


if __name__ == "__main__":
    main(out_dir(sys.argv[1:]))
