"""The busy-neighbour benchmark runs (one timed run per variant) and writes the table and plot its doc promises."""

import re

import pytest

from benchmarks.threads import main


@pytest.mark.slow
def test_threads_benchmark_writes_its_table_and_verdict(tmp_path):
    path = main(tmp_path, repeats=1)
    text = path.read_text()
    rows = [line for line in text.splitlines() if line.startswith("| ") and "variant" not in line]
    assert len(rows) == 3
    assert rows[0].startswith("| quiet machine, default threads |") and rows[0].endswith("| 1.00 |")
    assert "busy neighbour, default threads" in rows[1] and "cores forced" in rows[2]
    ratio = float(rows[1].rsplit("|", 2)[-2])
    verdict = re.search(r"takes ([0-9.]+)x the quiet run's time \(target: within 2x: (met|NOT met)\)", text)
    assert verdict and float(verdict.group(1)) == pytest.approx(ratio, abs=0.006)
    assert verdict.group(2) == ("met" if ratio <= 2 else "NOT met")
    assert (tmp_path / "threads.png").stat().st_size > 5_000
