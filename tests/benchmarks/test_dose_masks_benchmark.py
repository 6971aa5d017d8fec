"""The dose-mask benchmark runs end to end (quick mode) and writes what its doc promises."""

import pytest

from benchmarks.dose_masks import bench_dose_masks


@pytest.mark.slow
def test_quick_dose_benchmark_writes_tables_and_plots(tmp_path):
    path = bench_dose_masks(tmp_path, quick=True)
    text = path.read_text()
    assert "python -m benchmarks.dose_masks --quick" in text
    for row in ("| S2 |", "| SART 50 |", "| dose, light, exact |", "| dose, weakest, PDHG tol 0.02 |"):
        assert row in text, row
    speed = text.split("## Speed target")[1].split("## Per-target")[0]
    assert "| paper scale, 0.16 % E/N | light |" in speed and "| paper scale, 0.16 % E/N | weakest |" in speed
    # every row keeps its budgets: the solvers by construction, the others dimmed to them
    tables = text.split("## Accuracy and time per scene")[1]
    rows = [line for line in tables.splitlines() if line.startswith("| ") and "method" not in line]
    assert rows and all("| yes |" in line for line in rows)
    assert (tmp_path / "dose_pareto.png").stat().st_size > 10_000
    assert (tmp_path / "dose_quantisation.png").stat().st_size > 10_000
