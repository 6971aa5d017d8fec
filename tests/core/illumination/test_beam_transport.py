"""B_beam, the transport of the pixels' beams, against a brute-force integration of the beam model
and against the simulator's ``diffraction`` effect (two implementations of one model)."""

import numpy as np
import pytest

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.illumination.transport import transport_matrix
from napari_vlfe.core.labels import LABEL_E, LABEL_N
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice
from napari_vlfe.core.simulation.engine import simulate
from napari_vlfe.core.simulation.scene import Effect, Scene

ALPHA = 0.6


def _scene(seed=3):
    """40x / 0.95 air, 9 x 9 directions, 4 x 4 lenslets of 3.125 um; a 6 x 12 x 12 grid of 1.5 um
    (axial 2 um) voxels, a quarter of them E or N."""
    side = OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(13.7, 40, 40, "dmd"), 470)
    rays = RayBundle(side, 9, 4, 4)
    grid = VolumeGrid((6, 12, 12), (2.0, 1.5, 1.5), (-4.0, -8.25, -8.25))
    rng = np.random.default_rng(seed)
    labels = rng.choice([0, LABEL_E, LABEL_N], grid.shape, p=[0.75, 0.125, 0.125]).astype(np.uint8)
    return side, rays, grid, labels


def _brute_beam_column(side, rays, grid, labels, v, u, t, s, n_dirs=48, steps_per_plane=200):
    """The light the beam of ray (v, u, t, s) delivers to every voxel, integrated by brute force from
    the model's definition (not its code): directions drawn from the pixel's cell (width 2 k_max / U)
    convolved with the aperture's Gaussian spread, taken at the midpoints of n_dirs equal parts per
    axis and clipped to the NA; each line sampled in fine depth steps (its chord per step), attenuated
    by the E and N voxels it crossed before (alpha per axial crossing), and each cell's light spread
    over a box of one lenslet (m / M) around the cell's centre, overlap computed per neighbour."""
    na, n = side.objective.numerical_aperture, side.objective.immersion_index
    k_max = na / n
    width = 2 * k_max / rays.n_directions
    sigma = 0.8859 / 2.3548 * side.wavelength_um / (n * side.lateral_sample_spacing_um)
    rng = np.random.default_rng(0)
    draws = rng.uniform(-width / 2, width / 2, 2_000_000) + rng.normal(0, sigma, 2_000_000)
    offsets = np.quantile(draws, (np.arange(n_dirs) + 0.5) / n_dirs)
    centre = ((np.arange(rays.n_directions) + 0.5) / rays.n_directions * 2 - 1) * k_max
    kx = centre[u] + offsets[None, :]
    ky = centre[v] + offsets[:, None]
    kx, ky = np.broadcast_arrays(kx, ky)
    inside = kx**2 + ky**2 <= k_max**2
    kx, ky = kx[inside], ky[inside]
    weight = 1.0 / n_dirs**2
    kz = np.sqrt(1 - kx**2 - ky**2)
    sx, sy = kx / kz, ky / kz
    (dz, dy, dx), (z0, y0, x0) = grid.spacing_um, grid.origin_um
    nz, ny, nx = grid.shape
    h = dz / steps_per_plane
    z = z0 - dz / 2 + (np.arange(nz * steps_per_plane) + 0.5) * h  # midpoints of the steps
    d = side.lateral_sample_spacing_um
    ly = (np.arange(rays.n_t) - (rays.n_t - 1) / 2) * d
    lx = (np.arange(rays.n_s) - (rays.n_s - 1) / 2) * d
    py = ly[t] + sy[:, None] * z[None, :]
    px = lx[s] + sx[:, None] * z[None, :]
    k = np.floor((z - (z0 - dz / 2)) / dz).astype(int)
    j = np.floor((py - (y0 - dy / 2)) / dy).astype(int)
    i = np.floor((px - (x0 - dx / 2)) / dx).astype(int)
    k = np.broadcast_to(k, j.shape)
    ok = (j >= 0) & (j < ny) & (i >= 0) & (i < nx)
    step_w = h * np.sqrt(1 + sx**2 + sy**2)[:, None] / dz * np.ones_like(py)  # chord per step over dz
    lab = np.where(ok, labels[k, np.clip(j, 0, ny - 1), np.clip(i, 0, nx - 1)], 0)
    log_a = np.where(lab > 0, np.log(ALPHA), 0.0) * step_w
    # the model's transmission: what the line kept when it entered the cell (a voxel does not dim
    # its own light), so each step takes the log sum over the steps before its cell's first one
    before = np.cumsum(log_a, axis=1) - log_a
    cell = (k * ny + j) * nx + i
    starts = np.ones(cell.shape, bool)
    starts[:, 1:] = cell[:, 1:] != cell[:, :-1]
    first = np.maximum.accumulate(np.where(starts, np.arange(cell.shape[1])[None, :], 0), axis=1)
    before = np.take_along_axis(before, first, axis=1)
    light = np.zeros(grid.shape)
    np.add.at(light, (k[ok], j[ok], i[ok]), (weight * step_w * np.exp(before))[ok])
    # the lenslet aperture's box around each cell's centre, its overlap with each neighbour cell
    def box_weights(n_cells, spacing):
        centres = np.arange(n_cells) * spacing
        lo = np.maximum(centres[:, None] - d / 2, centres[None, :] - spacing / 2)
        hi = np.minimum(centres[:, None] + d / 2, centres[None, :] + spacing / 2)
        return np.clip(hi - lo, 0, None) / d  # (from, to)

    wy, wx = box_weights(ny, dy), box_weights(nx, dx)
    spread = np.einsum("kji,jb,ia->kba", light, wy, wx)
    return spread.ravel()


def test_b_beam_matches_a_brute_force_integration_of_the_beam_model():
    """Max deviation over 12 rays, relative to each column's brightest voxel (measured: 0.20 at
    q = 3, 0.038 at q = 8, 0.013 at q = 16 against 48 x 48 brute-force directions): the midpoint
    quadrature converges as about 1 / q, a voxel's edge crossing the beam being a step in the
    integrand. The thin line is off by the beam's whole width (about 7 times the peak)."""
    side, rays, grid, labels = _scene()
    beam = {q: transport_matrix(labels, grid, rays, alpha=ALPHA, model="beam", directions_per_pixel=q)
            for q in (3, 8, 16)}
    line = transport_matrix(labels, grid, rays, alpha=ALPHA)
    rng = np.random.default_rng(1)
    pupil = np.argwhere(rays.pupil())
    deviation = {q: 0.0 for q in beam} | {"line": 0.0}
    for _ in range(12):
        v, u = pupil[rng.integers(len(pupil))]
        t, s = rng.integers(0, 4, 2)
        column = np.ravel_multi_index((v, u, t, s), rays.shape)
        brute = _brute_beam_column(side, rays, grid, labels, v, u, t, s)[beam[16].voxel_index]
        assert brute.max() > 0
        for q, B in beam.items():
            got = B.matrix[:, column].toarray().ravel()
            deviation[q] = max(deviation[q], np.abs(got - brute).max() / brute.max())
        got = line.matrix[:, column].toarray().ravel()
        deviation["line"] = max(deviation["line"], np.abs(got - brute).max() / brute.max())
    print("max deviation from the brute-force beam, relative to the column's peak:", deviation)
    assert deviation[16] < 0.02
    assert deviation[8] < 0.05
    assert deviation[16] < deviation[8] < deviation[3]
    assert deviation["line"] > 10 * deviation[16]


def _squeeze(monkeypatch, squeezed):
    """``buffers``: the kernel's output buffers start at one entry, so it stops at every direction
    row's first columns and is asked again from there after each growth (a column asked again once
    kept its first attempt's cells as its own and lost entries), and the matrix's arrays, sized with
    no headroom, grow as the rows are copied in. ``candidates``: the sub-rays that
    can reach a near cell are found one by one even where nearly all can."""
    from napari_vlfe.core.illumination import _beam

    if squeezed == "buffers":
        monkeypatch.setattr(_beam, "_first_capacity", lambda n_rows, n_directions: 1)
        monkeypatch.setattr(_beam, "_OUTPUT_HEADROOM", 0.0)  # the matrix's arrays grown row after row
    elif squeezed == "candidates":  # each sub-ray's candidates found, never all taken at once
        monkeypatch.setattr(_beam, "ALL_CANDIDATES_FRACTION", 2.0)


@pytest.mark.parametrize("alpha, squeezed", [(1.0, None), (0.6, None), (0.0, None), (0.6, "buffers"),
                                             (0.6, "candidates")])
def test_b_beam_times_a_mask_is_the_simulated_light_with_attenuation_and_diffraction(alpha, squeezed, monkeypatch):
    """Two implementations of one model: B_beam's columns (per ray, its sub-rays' cells spread by
    the box) and the simulator (every lit sub-ray deposited into the volume, then each plane
    convolved with the box by scipy), opaque and transparent extremes included, with the kernel's
    buffers squeezed and every sub-ray's candidates found (:func:`_squeeze`)."""
    _squeeze(monkeypatch, squeezed)
    side, rays, grid, labels = _scene(seed=5)
    rng = np.random.default_rng(2)
    mask = rng.random(rays.shape) * (rng.random(rays.shape) < 0.4)
    B = transport_matrix(labels, grid, rays, alpha=alpha, model="beam", directions_per_pixel=4)
    scene = Scene(grid, [], side, side, mask, [Effect("attenuation"), Effect("diffraction", {"directions_per_pixel": 4})],
                  labels=labels, label_transmission=alpha)
    simulated = simulate(scene).illumination.astype(np.float64).ravel()[B.voxel_index]
    planned = B.matrix @ mask.ravel()
    assert np.all(np.isfinite(planned)) and planned.min() >= 0
    assert np.abs(planned - simulated).max() <= 1e-6 * simulated.max()
    assert B.model == "beam" and B.directions_per_pixel == 4


@pytest.mark.parametrize("alpha, squeezed", [(0.6, None), (0.0, None), (0.6, "candidates")])
def test_b_beam_columns_come_out_canonical(alpha, squeezed, monkeypatch):
    """B_beam says its rows are sorted within each column (scipy then trusts it, and no longer
    sorts 75 million entries): every column's rows strictly ascending (no row twice), and the same
    matrix as scipy's own sort of it, entry for entry."""
    _squeeze(monkeypatch, squeezed)
    side, rays, grid, labels = _scene(seed=7)
    B = transport_matrix(labels, grid, rays, alpha=alpha, model="beam", directions_per_pixel=3).matrix
    assert B.has_sorted_indices and B.nnz > 0
    column_of = np.repeat(np.arange(B.shape[1]), np.diff(B.indptr))
    same_column = column_of[1:] == column_of[:-1]
    assert np.all(np.diff(B.indices.astype(np.int64))[same_column] > 0)
    resorted = B.copy()
    resorted.has_sorted_indices = False
    resorted.sort_indices()
    assert np.array_equal(resorted.indices, B.indices) and np.array_equal(resorted.data, B.data)


@pytest.mark.parametrize("share", [0.25, 0.01])
def test_walking_every_sub_ray_gives_the_matrix_the_candidates_give(share, monkeypatch):
    """A sub-ray that is not a candidate enters no cell whose box reaches E or N, so walking it adds
    nothing: B_beam with every sub-ray walked equals, entry for entry, B_beam with only the
    candidates walked. Dense labels (a quarter E or N) take the every-sub-ray path by default,
    sparse ones (1 %) find each sub-ray's candidates, and the candidates leave sub-rays out there."""
    from napari_vlfe.core.illumination import _beam
    from napari_vlfe.core.optics.beams import beam_kernel, beam_sub_rays

    side, rays, grid, _ = _scene()
    rng = np.random.default_rng(11)
    labels = rng.choice([0, LABEL_E, LABEL_N], grid.shape, p=[1 - share, share / 2, share / 2]).astype(np.uint8)
    slope_y, slope_x, weight = beam_sub_rays(rays, 3)
    kernel = beam_kernel(grid.spacing_um[1], rays.lenslet_spacing_um, 0.0)
    near = _beam.beam_rows_near(labels, kernel, kernel)
    # the sub-rays that carry light, laid out as the candidates are: (V, q, U x T x S), u the slowest
    lit = ((weight > 0) & rays.pupil()[:, :, None]).transpose(0, 2, 1)
    walked = np.repeat(lit, rays.n_t * rays.n_s, axis=2)
    candidates = _beam._candidates(near, grid, rays, slope_y, slope_x, weight)
    if share == 0.25:
        assert candidates.all()  # nearly every middle sub-ray enters a near cell: all are walked
    else:
        assert 0 < np.count_nonzero(candidates & walked) < 0.5 * np.count_nonzero(walked)
    given = transport_matrix(labels, grid, rays, alpha=0.6, model="beam", directions_per_pixel=3).matrix
    monkeypatch.setattr(_beam, "ALL_CANDIDATES_FRACTION", 0.0 if share == 0.01 else 2.0)  # the other path
    other = transport_matrix(labels, grid, rays, alpha=0.6, model="beam", directions_per_pixel=3).matrix
    assert given.nnz > 0
    assert np.array_equal(given.indptr, other.indptr) and np.array_equal(given.indices, other.indices)
    assert np.array_equal(given.data, other.data)


def test_b_beam_on_labels_no_ray_reaches_and_empty_labels():
    side, rays, grid, labels = _scene()
    empty = transport_matrix(np.zeros(grid.shape, np.uint8), grid, rays, model="beam", directions_per_pixel=2)
    assert empty.matrix.shape == (0, rays.n_rays) and empty.matrix.nnz == 0
    far = VolumeGrid(grid.shape, grid.spacing_um, (grid.origin_um[0], 500.0, 500.0))  # beside every beam
    B = transport_matrix(labels, far, rays, model="beam", directions_per_pixel=2)
    assert B.matrix.nnz == 0 and B.matrix.shape[0] == np.count_nonzero(labels)


def test_transport_model_arguments_are_checked():
    side, rays, grid, labels = _scene()
    with pytest.raises(ValueError, match="model"):
        transport_matrix(labels, grid, rays, model="tube")
    with pytest.raises(ValueError, match="directions_per_pixel"):
        transport_matrix(labels, grid, rays, directions_per_pixel=3)
    with pytest.raises(ValueError, match="directions_per_pixel"):
        transport_matrix(labels, grid, rays, model="beam", directions_per_pixel=0)
    with pytest.raises(ValueError, match="chunk_directions"):
        transport_matrix(labels, grid, rays, model="beam", chunk_directions=2)


def test_a_cancel_mid_build_returns_and_leaves_no_worker_waiting():
    """The caller's report raising (a cancel) between two direction rows ends the build: the rows not
    begun are dropped, the rows running finish (a worker never waits for an output buffer: in an
    earlier version one could, and a row that took its buffer after the rows behind it had taken
    them all waited forever; that race is not forced here), and the next build gives the matrix."""
    import threading

    from napari_vlfe.core.progress import Cancelled
    from napari_vlfe.core.threads import thread_limits

    side, rays, grid, labels = _scene(seed=5)
    outcome = {}

    def build():
        def cancel(done, total, message):
            if done >= 2:
                raise Cancelled()

        try:
            with thread_limits(2):
                transport_matrix(labels, grid, rays, alpha=0.6, model="beam", directions_per_pixel=4,
                                 progress=cancel)
        except Cancelled:
            outcome["cancelled"] = True

    worker = threading.Thread(target=build, daemon=True)
    worker.start()
    worker.join(60)
    assert not worker.is_alive() and outcome.get("cancelled")
    with thread_limits(2):
        B = transport_matrix(labels, grid, rays, alpha=0.6, model="beam", directions_per_pixel=4)
    assert B.matrix.nnz > 0 and B.matrix.shape == (np.count_nonzero(labels), rays.n_rays)
