"""Matplotlib figures for the demo and benchmarks (Agg backend, written atomically)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .core._atomic import atomic_path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    plt = _pyplot()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return Path(path)


def raw_with_grid(raw: np.ndarray, centres_xy: np.ndarray, pitch_px: float, title: str, path: str | Path,
                  rotation_deg: float = 0.0) -> Path:
    """The raw sensor image with lenslet boundaries drawn around each lenslet centre."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    lo, hi = np.percentile(raw, [0.5, 99.5])
    ax.imshow(raw, cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
    theta = np.deg2rad(rotation_deg)
    ex = np.array([np.cos(theta), np.sin(theta)]) * pitch_px / 2
    ey = np.array([-np.sin(theta), np.cos(theta)]) * pitch_px / 2
    corners = np.array([-ex - ey, ex - ey, ex + ey, -ex + ey, -ex - ey])
    from matplotlib.collections import LineCollection

    squares = [c + corners for c in centres_xy.reshape(-1, 2)]
    ax.add_collection(LineCollection(squares, colors="tab:orange", linewidths=0.4, alpha=0.8))
    ax.plot(centres_xy[..., 0].ravel(), centres_xy[..., 1].ravel(), ".", color="tab:cyan", ms=1.5)
    ax.set_xlim(-0.5, raw.shape[1] - 0.5)
    ax.set_ylim(raw.shape[0] - 0.5, -0.5)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("sensor x (px)")
    ax.set_ylabel("sensor y (px)")
    return save_figure(fig, path)
