"""The closed-loop benchmark runs end to end (three iterations) and writes what its doc promises."""

import pytest

from benchmarks.closed_loop import bench_closed_loop


@pytest.mark.slow
def test_closed_loop_benchmark_writes_its_tables_and_plot(tmp_path):
    text = bench_closed_loop(tmp_path, iterations=3, pip_dry_run=False)
    assert (tmp_path / "closed_loop.md").read_text() == text
    for heading in ("### S2, 3 iterations", "### S1, 3 iterations", "## Time per stage", "## The calibration T",
                    "## NWB records: the decision"):
        assert heading in text, heading
    assert "| reconstruct | computation |" in text and "| project | device |" in text
    assert "Beside one busy neighbour" in text and "against the target of 60 ms (median)" in text
    assert "installed `ome-writers`" in text and "requires `numpy>=2`" in text
    assert (tmp_path / "closed_loop.png").stat().st_size > 10_000
