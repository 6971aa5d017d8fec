"""The mask benchmark runs end to end (quick mode) and writes what its doc promises."""

import re

import pytest

from benchmarks.masks import bench_masks


@pytest.mark.slow
def test_quick_mask_benchmark_writes_table_and_plot(tmp_path):
    path = bench_masks(tmp_path, quick=True)
    text = path.read_text()
    assert "python -m benchmarks.masks --quick" in text
    # every strategy is timed alone, and the shared pass is its own row
    for row in ("| S1 |", "| S2 |", "| S3 |", "| S1+S2+S3 shared pass |", "| SART 10 |", "| FISTA to SART-10 residual |"):
        assert row in text, row
    assert "/ 3" not in text and "per strategy (ms)" not in text
    speed = text.split("## Speed against the paper and the targets")[1].split("## Scaling")[0]
    first_row = next(line for line in speed.splitlines() if line.startswith("| paper scale"))
    cells = [c.strip() for c in first_row.strip("|").split("|")]
    s1, s2, s3, shared = (float(c) for c in cells[1:5])
    assert all(v > 0 for v in (s1, s2, s3, shared))
    assert re.search(r"Cold start.*ray cast \d+\.\d+ s", text.replace("\n", " "))
    # the jobs against the references written in the benchmarks, each with its ratio and check
    references = text.split("## Against references written here")[1].split("## Scaling")[0]
    for job in ("| B, thin lines (s) |", "| simulator's walk, one thread (ns per voxel step) |", "| SART-10 (s) |",
                "| FISTA, 100 iterations (s) |"):
        row = next(line for line in references.splitlines() if line.startswith(job))
        assert re.search(r"\| \d+\.\d\dx \|", row), row
    assert re.search(r"light equal to \d\.\de-\d+ of the maximum", references)
    assert (tmp_path / "mask_pareto.png").stat().st_size > 10_000
