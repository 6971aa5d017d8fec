import numpy as np
import pytest

from napari_vlfe.core.imaging.forward import synthetic_microsphere_sample
from napari_vlfe.core.imaging.lightfield import LightField, decode_lightfield
from napari_vlfe.core.imaging.raw_io import correct_raw
from napari_vlfe.core.imaging.refocus import focal_stack, focal_stack_dask


def _decoded(side, centre, radius=1.0, n=(16, 16)):
    sample = synthetic_microsphere_sample(side, n, centres_um=[centre], radii_um=radius, seed=0)
    corrected = correct_raw(sample.raw, sample.dark, sample.white)
    return decode_lightfield(corrected, sample.lenslet_grid, side), sample


@pytest.mark.parametrize("plane", [1, 3, 5, 8, 9])
def test_point_refocuses_sharpest_at_its_depth(small_side, plane):
    depths = small_side.default_depths_um()
    lf, sample = _decoded(small_side, (depths[plane], 0.0, 0.0))
    stack = focal_stack(lf)
    peak = stack.data.max(axis=(1, 2))
    assert abs(int(np.argmax(peak)) - plane) <= 1
    assert np.argmax(peak) == plane  # in practice exactly on its plane


@pytest.mark.parametrize("supersample", [1, 3])
def test_uniform_light_field_refocuses_uniform_to_the_borders(small_side, supersample):
    aperture_lf, _ = _decoded(small_side, (0.0, 0.0, 0.0))
    flat = LightField(np.where(aperture_lf.aperture[:, :, None, None], 1.0, 0.0).astype(np.float32)
                      * np.ones_like(aperture_lf.data), small_side, aperture_lf.aperture)
    stack = focal_stack(flat, supersample=supersample)
    # normalised by the rays reaching each pixel: no darkening at the borders, and no holes between
    # lenslets on a supersampled grid, even on the native plane
    assert np.allclose(stack.data, 1.0, atol=1e-5)


def test_grid_units_and_default_planes(small_side):
    lf, _ = _decoded(small_side, (0.0, 0.0, 0.0))
    stack = focal_stack(lf)
    assert stack.grid.spacing_um[0] == pytest.approx(small_side.depth_of_field_um())
    assert stack.grid.spacing_um[2] == pytest.approx(125 / 40)
    assert stack.grid.napari_kwargs()["units"] == ("um", "um", "um")
    super_stack = focal_stack(lf, [0.0], supersample=3)
    assert super_stack.data.shape == (1, 46, 46)


def test_depth_outside_focusable_range(small_side):
    lf, _ = _decoded(small_side, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="outside the focusable range"):
        focal_stack(lf, [0.0, 50.0])
    with pytest.raises(ValueError, match="increase strictly"):
        focal_stack(lf, [1.0, 0.0])
    assert focal_stack(lf, [0.0, 50.0], allow_outside_range=True).data.shape[0] == 2


def test_dask_chunks_equal_in_memory(small_side):
    lf, _ = _decoded(small_side, (2.0, 1.0, 3.0), n=(20, 18))
    reference = focal_stack(lf).data
    lazy = focal_stack_dask(lf, chunks=(3, 7, 8))
    assert lazy.data.chunks[0][0] == 3
    assert np.allclose(lazy.data.compute(), reference, atol=1e-5)
    assert np.allclose(focal_stack(lf, chunks=(2, 20, 20)).data, reference, atol=1e-5)


@pytest.mark.cluster
def test_runs_on_a_distributed_local_cluster(small_side, dask_client):
    lf, _ = _decoded(small_side, (0.0, 0.0, 0.0))
    reference = focal_stack(lf).data
    result = focal_stack(lf, client=dask_client, chunks=(4, 8, 8))
    assert np.allclose(result.data, reference, atol=1e-5)


def test_progress_and_cancel(small_side, monkeypatch):
    from napari_vlfe.core.imaging import refocus
    from napari_vlfe.core.progress import Cancelled

    # batches of one plane per thread (real light fields make batches of about 2e8 view samples)
    monkeypatch.setattr(refocus, "BATCH_TAPS", 1)

    lf, _ = _decoded(small_side, (0.0, 0.0, 0.0))
    seen = []

    def stop_after_two(done, total, message):
        seen.append(done)
        if done >= 2:
            raise Cancelled()

    import numba

    n_planes = lf.side.default_depths_um().size
    with pytest.raises(Cancelled):
        focal_stack(lf, progress=stop_after_two)
    # reported between batches; stopped at the first report past plane 2
    batch = numba.get_num_threads()
    assert seen == list(range(0, seen[-1] + 1, batch)) and 2 <= seen[-1]
    assert n_planes > batch  # so the stop came before the end
