"""The warm-up fills numba's cache with what a first mask needs: a later process loads, not compiles."""

import json
import os
import subprocess
import sys

import pytest

# a first mask in a fresh process; it reports numba's own cache statistics for every kernel it ran
FIRST_MASK = """
import json, numba
from napari_vlfe.core.illumination.masks import compute_mask
from napari_vlfe.core.simulation.samples import shadowed_target
labels, grid, rays = shadowed_target()
compute_mask(labels, grid, rays, "S2")
from numba.core.registry import CPUDispatcher
import gc
stats = {"hits": 0, "misses": 0}
for obj in gc.get_objects():
    if isinstance(obj, CPUDispatcher) and obj.__module__.startswith("napari_vlfe"):
        stats["hits"] += sum(obj.stats.cache_hits.values())
        stats["misses"] += sum(obj.stats.cache_misses.values())
print(json.dumps(stats))
"""


@pytest.mark.slow
def test_warm_up_fills_the_cache_a_first_mask_reads(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))

    def first_mask():
        done = subprocess.run([sys.executable, "-c", FIRST_MASK], env=env, capture_output=True, text=True, check=True,
                              timeout=300)
        return json.loads(done.stdout.strip().splitlines()[-1])

    # on an empty cache the first mask compiles its kernels (and leaves them in the cache)
    cold = first_mask()
    assert cold["misses"] > 0 and cold["hits"] == 0
    # a fresh cache, warmed by the command a user runs after installing
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "warmed")
    done = subprocess.run([sys.executable, "-c", "import sys; from napari_vlfe.cli import main; sys.exit(main())",
                           "warm-up", "--processes", "2"], env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "ray cast, B and solvers:" in done.stdout
    warm = first_mask()
    # every kernel the mask runs comes from the cache: nothing compiled (callees come inside their callers)
    assert warm["misses"] == 0 and warm["hits"] > 0
