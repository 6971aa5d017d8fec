"""The traversal's entry points refuse what their kernels cannot take safely; its own exponential
agrees with numpy's."""

import numpy as np
import pytest

from napari_vlfe.core.grid import VolumeGrid


def test_walks_refuse_outputs_of_the_wrong_size():
    """The kernels write without bounds checks: a counts array of one entry per lenslet instead of
    one per ray (a slip in the caller) crashed the process; it is refused with the expected form."""
    from napari_vlfe.core.illumination.traversal import COUNT, FILL, walk_rays, walk_voxels

    grid = VolumeGrid((4, 6, 6), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    labels = np.zeros(grid.shape, np.uint8)
    labels[1:3, 2:4, 2:4] = 2
    row_of_voxel = np.full(grid.shape, -1, np.int32)
    row_of_voxel[labels > 0] = np.arange(np.count_nonzero(labels), dtype=np.int32)
    log_alpha = np.full(np.count_nonzero(labels), np.log(0.5))
    lens = np.linspace(-2.0, 2.0, 3), np.linspace(-2.0, 2.0, 3)
    slopes = np.zeros((2, 2)), np.zeros((2, 2))
    n_rays = 2 * 2 * 3 * 3
    with pytest.raises(ValueError, match=f"counts must be int64 of shape \\({n_rays},\\)"):
        walk_rays(COUNT, grid, *lens, *slopes, row_of_voxel, log_alpha, counts=np.zeros(n_rays - 1, np.int64))
    with pytest.raises(ValueError, match="counts must be int64"):
        walk_rays(COUNT, grid, *lens, *slopes, row_of_voxel, log_alpha, counts=np.zeros(n_rays, np.int32))
    with pytest.raises(ValueError, match="indptr must be int64"):
        walk_rays(FILL, grid, *lens, *slopes, row_of_voxel, log_alpha, indptr=np.zeros(n_rays, np.int64),
                  indices=np.zeros(4, np.int32), data=np.zeros(4))
    counts = np.zeros(n_rays, np.int64)
    walk_rays(COUNT, grid, *lens, *slopes, row_of_voxel, log_alpha, counts=counts)
    indptr = np.concatenate([[0], np.cumsum(counts)])
    with pytest.raises(ValueError, match="indices \\(int32\\) and data must hold"):
        walk_rays(FILL, grid, *lens, *slopes, row_of_voxel, log_alpha, indptr=indptr,
                  indices=np.zeros(int(indptr[-1]) - 1, np.int32), data=np.zeros(int(indptr[-1])))
    # the right sizes work: every ray here crosses the 2 x 2 x 2 block or misses it whole
    assert set(np.unique(counts)) <= {0, 2}
    # the voxel-driven walk allocates its own outputs: it refuses a mode it has none for, and FILL
    # without a transmission per labelled voxel
    with pytest.raises(ValueError, match="walk_voxels computes STATES .* or FILL"):
        walk_voxels(COUNT, grid, *lens, *slopes, labels)
    with pytest.raises(ValueError, match="log_alpha must hold a value per labelled voxel"):
        walk_voxels(FILL, grid, *lens, *slopes, labels, log_alpha=log_alpha[:-1])
    voxel_indptr, _, _ = walk_voxels(FILL, grid, *lens, *slopes, labels, log_alpha=log_alpha)
    assert np.array_equal(voxel_indptr, indptr)


def test_the_vectorised_exponential_is_within_one_ulp_of_numpys():
    """B's transmissions come from the traversal's own exp (a loop the compiler vectorises); held
    against numpy's over every exponent a transmission takes: 0 (nothing crossed yet), the
    subnormal edge, the log transmissions of a few voxels and of thousands, to where the clamp
    holds the result a normal float64. Past the clamp the result is tiny and positive, never NaN."""
    from napari_vlfe.core.illumination.traversal import _exp_into

    x = np.concatenate([[0.0, -0.0, -5e-324, -1e-300], -np.logspace(-300, np.log10(708.0), 20001),
                        np.linspace(-708.0, 0.0, 200001), np.linspace(0.0, 708.0, 2001)])
    out = _exp_into(x, np.empty_like(x))
    expected = np.exp(x)
    assert np.all(np.abs(out - expected) <= np.spacing(expected))
    assert out[0] == 1.0 and out[1] == 1.0
    beyond = _exp_into(np.array([-709.0, -1e4, -np.inf]), np.empty(3))
    assert np.all(np.isfinite(beyond)) and np.all((beyond > 0) & (beyond < 1e-300))



_JOIN_IN_A_FRESH_PROCESS = """
import sys
import numpy as np
from napari_vlfe.core.illumination.traversal import _concatenate_releasing

def peak_mib():
    # this process's own high-water mark (getrusage's ru_maxrss carries the parent's across exec)
    with open("/proc/self/status") as status:
        return int(status.read().split("VmHWM:")[1].split("kB")[0]) / 1024

parts = [np.full(n, k, np.int32) for k, n in enumerate([8_000_000, 24_000_000, 16_000_000, 16_000_000])]
expected_sum = sum(int(p.sum(dtype=np.int64)) for p in parts)
before = peak_mib()
if sys.argv[1] == "releasing":
    joined = _concatenate_releasing(parts, np.int32)
else:
    joined = np.concatenate(parts)
print(peak_mib() - before, joined.nbytes / 2**20, int(joined.sum(dtype=np.int64)) == expected_sum)
"""


def test_joining_the_parts_of_b_holds_one_part_beside_the_result_not_all_of_them():
    """B's threads each return a part; joining them with np.concatenate held every part and the
    whole result in memory at once (the dense scene's B_beam, 573 MiB, when it was joined so, peaked
    at 1,378 MiB resident; 864 MiB with this join). Each part is freed as soon as it is copied, so
    the process's peak resident memory grows by about the largest part, not by the result;
    np.concatenate, measured the same way in a fresh process, grows it by the whole result."""
    import subprocess
    import sys

    def grown(how):
        out = subprocess.run([sys.executable, "-c", _JOIN_IN_A_FRESH_PROCESS, how], capture_output=True, text=True,
                             check=True, timeout=120).stdout.split()
        assert out[2] == "True", out
        return float(out[0]), float(out[1])

    releasing, result_mib = grown("releasing")
    concatenated, _ = grown("concatenate")
    largest_part_mib = 24_000_000 * 4 / 2**20
    assert concatenated >= 0.9 * result_mib  # the measure sees what np.concatenate holds
    assert releasing <= largest_part_mib + 8
