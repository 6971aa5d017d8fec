"""Matplotlib figures for the demo and benchmarks (Agg backend, written atomically)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from napari_vlfe.core.io.atomic import atomic_path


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


#: frames are shown at most this many pixels across (block means beyond)
MAX_SHOWN_PX = 1200


def _binned(image: np.ndarray, most: int) -> np.ndarray:
    """``image`` binned by the least whole factor that brings its larger side to ``most`` or below."""
    factor = max(1, int(np.ceil(max(image.shape) / most)))
    if factor == 1:
        return image
    h, w = (image.shape[0] // factor) * factor, (image.shape[1] // factor) * factor
    return image[:h, :w].reshape(h // factor, factor, w // factor, factor).mean(axis=(1, 3))


def raw_with_grid(raw: np.ndarray, centres_xy: np.ndarray, pitch_px: float, title: str, path: str | Path,
                  rotation_deg: float = 0.0) -> Path:
    """The raw sensor image with lenslet boundaries drawn around each lenslet centre."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    # the figure is 840 px wide: a large frame is shown binned (block means), in its own pixel
    # coordinates; matplotlib would otherwise hold an RGBA copy of the whole frame in float64
    # (180 MB for 2160 x 2592, the peak of a whole reconstruction)
    shown = _binned(np.asarray(raw, dtype=np.float32), MAX_SHOWN_PX)
    lo, hi = np.percentile(shown, [0.5, 99.5])
    ax.imshow(shown, cmap="gray", vmin=lo, vmax=hi, interpolation="nearest",
              extent=(-0.5, raw.shape[1] - 0.5, raw.shape[0] - 0.5, -0.5))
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


def perspective_montage(views: np.ndarray, path: str | Path, step: int = 2, title: str = "") -> Path:
    """Grid of sub-aperture views L[v, u] (every ``step``-th direction inside the NA)."""
    plt = _pyplot()
    n_v, n_u = views.shape[:2]
    vs = list(range(step // 2, n_v, step))
    us = list(range(step // 2, n_u, step))
    finite = views[np.isfinite(views)]
    lo, hi = (np.percentile(finite, [1, 99.5]) if finite.size else (0, 1))
    fig, axes = plt.subplots(len(vs), len(us), figsize=(1.2 * len(us), 1.2 * len(vs)))
    for i, v in enumerate(vs):
        for j, u in enumerate(us):
            ax = np.atleast_2d(axes)[i, j]
            ax.axis("off")
            if np.isfinite(views[v, u]).any():
                ax.imshow(views[v, u], cmap="gray", vmin=lo, vmax=hi, interpolation="nearest")
    fig.suptitle(title or "perspective views L[v, u] (blank: outside the NA)", fontsize=9)
    return save_figure(fig, path)


def volume_montage(volumes: dict, path: str | Path, n_planes: int = 6, title: str = "") -> Path:
    """One row per volume: evenly chosen xy planes, then an xz section through the brightest row."""
    plt = _pyplot()
    names = list(volumes)
    first = volumes[names[0]]
    n_z = first.data.shape[0]
    planes = np.unique(np.linspace(0, n_z - 1, min(n_planes, n_z)).round().astype(int))
    fig, axes = plt.subplots(len(names), len(planes) + 1, figsize=(1.9 * (len(planes) + 1), 2.0 * len(names)),
                             squeeze=False)
    for r, name in enumerate(names):
        vol = volumes[name]
        data = np.asarray(vol.data, dtype=np.float32)
        hi = float(np.percentile(data, 99.9)) or 1.0
        dz, dy, dx = vol.grid.spacing_um
        for c, k in enumerate(planes):
            ax = axes[r, c]
            ax.imshow(data[k], cmap="magma", vmin=0, vmax=hi, interpolation="nearest",
                      extent=(vol.grid.x_um[0], vol.grid.x_um[-1], vol.grid.y_um[-1], vol.grid.y_um[0]))
            ax.set_title(f"{name}\nz = {vol.grid.z_um[k]:.1f} um", fontsize=7)
            ax.tick_params(labelsize=5)
        row = int(np.argmax(data.sum(axis=(0, 2))))
        ax = axes[r, -1]
        ax.imshow(data[:, row, :], cmap="magma", vmin=0, vmax=hi, aspect=dz / dx, interpolation="nearest",
                  extent=(vol.grid.x_um[0], vol.grid.x_um[-1], vol.grid.z_um[-1], vol.grid.z_um[0]))
        ax.set_title(f"xz at y = {vol.grid.y_um[row]:.1f} um", fontsize=7)
        ax.set_xlabel("x (um)", fontsize=6)
        ax.set_ylabel("z (um)", fontsize=6)
        ax.tick_params(labelsize=5)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


def lenslet_deviation_map(quality, title: str, path: str | Path) -> Path:
    """Each lenslet's distance from the model by its edges (:func:`~.lenslet_residuals.lenslet_quality`),
    with the lenslets left out (cut by the exposed area, shaded, dark) drawn in their own colours and
    the farthest ones ringed."""
    from matplotlib.colors import ListedColormap

    plt = _pyplot()
    deviation = quality.edge_deviation_px
    p99, worst = quality.edge_stats()
    fig, ax = plt.subplots(figsize=(7, 6))
    top = max(0.5, float(np.nanmax(deviation))) if np.isfinite(deviation).any() else 0.5
    im = ax.imshow(deviation, cmap="magma", vmin=0, vmax=top, interpolation="nearest")
    left_out = np.ma.masked_where(~np.isin(quality.classes, (1, 2, 3)), quality.classes)
    ax.imshow(left_out, cmap=ListedColormap(["#3a7bd5", "#2ca02c", "#7f7f7f"]), vmin=1, vmax=3,
              interpolation="nearest")
    for t, s, _, _, _ in quality.worst(5):
        ax.add_patch(plt.Circle((s, t), 1.5, fill=False, color="cyan", lw=1.2))
    fig.colorbar(im, ax=ax, label="edge-midpoint centre - model (px)")
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(color="#3a7bd5", label=f"cut ({quality.count('cut')})"),
                       Patch(color="#2ca02c", label=f"shaded ({quality.count('shaded')})"),
                       Patch(color="#7f7f7f", label=f"dark ({quality.count('dark')})")],
              loc="upper right", fontsize=7, framealpha=0.8)
    ax.set_xlabel("lenslet column s")
    ax.set_ylabel("lenslet row t")
    stats = f"max {worst:.2f} px, 99 % {p99:.2f} px" if np.isfinite(p99) else "none measured"
    ax.set_title(f"{title}\n{quality.count('measured'):,} lenslets measured by their edges: {stats}", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)
