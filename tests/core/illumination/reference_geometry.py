"""Ray geometry written out from DESIGN.md for the tests, independent of the code under test.

Directions come from spherical angles (theta from the direction cosines' length, phi from their
ratio), not from the code's ``k / sqrt(1 - kx^2 - ky^2)``; cells a ray enters come from two
brute-force methods: an exact segment-box intersection against every candidate cell (vectorised
over all cells), and dense point sampling along the ray.
"""

import numpy as np

TOUCH = 1e-9  # a chord shorter than this fraction of the smallest spacing is a touch, not an entry (DESIGN)


def in_pupil(rays, v, u) -> bool:
    """DESIGN.md: a direction carries light when its sample centre is inside the NA,
    ((u + 0.5)/U * 2 - 1)^2 + ((v + 0.5)/V * 2 - 1)^2 <= 1."""
    n = rays.n_directions
    return ((u + 0.5) / n * 2 - 1) ** 2 + ((v + 0.5) / n * 2 - 1) ** 2 <= 1 + 1e-12


def direction_slopes(rays, v, u):
    """(dy/dz, dx/dz) of direction (v, u): kx, ky from the sine condition, then the ray's polar
    angle theta (sin theta = |k|) and azimuth phi; the lateral shift per um of depth is tan(theta)
    along phi."""
    o = rays.side.objective
    n = rays.n_directions
    kx = ((u + 0.5) / n * 2 - 1) * o.numerical_aperture / o.immersion_index
    ky = ((v + 0.5) / n * 2 - 1) * o.numerical_aperture / o.immersion_index
    theta = np.arcsin(np.hypot(kx, ky))
    phi = np.arctan2(ky, kx)
    # sin(pi) is 1.2e-16, not 0: an axis-parallel component is exactly 0 when its cosine is
    return (0.0 if ky == 0 else np.tan(theta) * np.sin(phi)), (0.0 if kx == 0 else np.tan(theta) * np.cos(phi))


def lenslet_centre(rays, t, s):
    """(y, x) where ray (., ., t, s) crosses z = 0: (t - (T-1)/2) d, (s - (S-1)/2) d, d = m / M."""
    d = rays.side.microlens_array.pitch_um / rays.side.objective.magnification
    return (t - (rays.n_t - 1) / 2) * d, (s - (rays.n_s - 1) / 2) * d


def cell_chords(grid, y0, x0, sy, sx, cells=None):
    """Entry depth and chord length of the line (y0 + sy z, x0 + sx z) in each cell (N, 3) of the
    grid (default every cell): exact segment-box intersection, vectorised. ``y0`` and ``x0`` may be
    arrays of R lines of one direction: the results are then (R, N). Cells are half-open [lo, hi)
    for a line parallel to an axis."""
    if cells is None:
        cells = np.stack(np.unravel_index(np.arange(int(np.prod(grid.shape))), grid.shape), axis=1)
    cells = np.asarray(cells)
    spacing = np.asarray(grid.spacing_um)
    lo = np.asarray(grid.origin_um) - spacing / 2 + cells * spacing
    hi = lo + spacing
    shape = np.broadcast(np.asarray(y0)[..., None], lo[:, 0]).shape
    enter, leave = np.broadcast_to(lo[:, 0], shape).copy(), np.broadcast_to(hi[:, 0], shape).copy()
    for axis, origin, slope in ((1, y0, sy), (2, x0, sx)):
        origin = np.asarray(origin, dtype=np.float64)[..., None]
        if slope == 0:
            inside = (lo[:, axis] <= origin) & (origin < hi[:, axis])
            enter = np.where(inside, enter, np.inf)
            continue
        a = (lo[:, axis] - origin) / slope
        b = (hi[:, axis] - origin) / slope
        enter = np.maximum(enter, np.minimum(a, b))
        leave = np.minimum(leave, np.maximum(a, b))
    length = np.clip(leave - enter, 0, None) * np.sqrt(1 + sx * sx + sy * sy)
    return enter, np.where(np.isfinite(length), length, 0.0)


def entered_cells(grid, y0, x0, sy, sx, cells=None):
    """The cells the line enters (chord above the touch threshold), ordered by entry depth, with chords."""
    if cells is None:
        cells = np.stack(np.unravel_index(np.arange(int(np.prod(grid.shape))), grid.shape), axis=1)
    enter, length = cell_chords(grid, y0, x0, sy, sx, cells)
    keep = length > TOUCH * min(grid.spacing_um)
    order = np.argsort(enter[keep], kind="stable")
    return np.asarray(cells)[keep][order], length[keep][order]


def sampled_cells(grid, y0, x0, sy, sx, samples_per_um=2000):
    """The cells hit by dense points along the line (a second, approximate brute force): a set of (k, j, i)."""
    spacing = np.asarray(grid.spacing_um)
    z_lo = grid.origin_um[0] - spacing[0] / 2
    z = z_lo + (np.arange(int(grid.shape[0] * spacing[0] * samples_per_um)) + 0.5) / samples_per_um
    points = np.stack([z, y0 + sy * z, x0 + sx * z], axis=1)
    index = np.floor((points - (np.asarray(grid.origin_um) - spacing / 2)) / spacing).astype(int)
    inside = np.all((index >= 0) & (index < np.asarray(grid.shape)), axis=1)
    return {tuple(c) for c in np.unique(index[inside], axis=0)}


def reference_states(labels, grid, rays):
    """Ray-cast states by the definition: for each ray, its first entry into an E cell and into an N
    cell (exact segment-box intersections against every labelled cell, all rays of a direction at once)."""
    labelled = np.argwhere(labels > 0)
    is_e = labels[tuple(labelled.T)] == 1
    out = np.zeros(rays.shape, np.uint8)
    t, s = np.meshgrid(np.arange(rays.n_t), np.arange(rays.n_s), indexing="ij")
    y0, x0 = lenslet_centre(rays, t.ravel(), s.ravel())
    for v, u in np.ndindex(rays.n_directions, rays.n_directions):
        if not in_pupil(rays, v, u):
            continue  # no light outside the NA
        enter, length = cell_chords(grid, y0, x0, *direction_slopes(rays, v, u), labelled)
        entered = length > TOUCH * min(grid.spacing_um)
        first_e = np.where(entered & is_e, enter, np.inf).min(axis=1, initial=np.inf)
        first_n = np.where(entered & ~is_e, enter, np.inf).min(axis=1, initial=np.inf)
        hit_e, hit_n = np.isfinite(first_e), np.isfinite(first_n)
        state = hit_e * 1 | hit_n * 2 | (hit_n & (first_n < first_e)) * 4
        out[v, u] = state.reshape(rays.n_t, rays.n_s)
    return out


def reference_transport(labels, grid, rays, alpha_e, alpha_n):
    """B (dense, rows = labelled voxels in flat order, columns = rays) from its definition: the
    cells each ray enters (exact segment-box intersections), the transmission alpha^(l / dz) of
    each labelled cell before, times the chord's weight l / dz. A Python loop: keep the rays few."""
    labelled = np.argwhere(labels > 0)
    flat = np.flatnonzero(labels.ravel())
    row = {int(v): i for i, v in enumerate(flat)}
    dz = grid.spacing_um[0]
    out = np.zeros((flat.size, int(np.prod(rays.shape))))
    for j, (v, u, t, s) in enumerate(np.ndindex(rays.shape)):
        if not in_pupil(rays, v, u):
            continue  # no light outside the NA: an empty column
        cells, chords = entered_cells(grid, *lenslet_centre(rays, t, s), *direction_slopes(rays, v, u), labelled)
        transmission = 1.0
        for (k, y, x), chord in zip(cells, chords):
            out[row[int(np.ravel_multi_index((k, y, x), grid.shape))], j] = transmission * chord / dz
            transmission *= (alpha_e if labels[k, y, x] == 1 else alpha_n) ** (chord / dz)
    return out
