"""The beam-transport benchmark runs end to end (quick mode), writes its doc and splices its section
into the docs it names."""

import pytest

from benchmarks.beam_transport import END, START, _splice, bench_beam_transport


@pytest.mark.slow
def test_quick_beam_benchmark_writes_its_tables_and_splices_them(tmp_path):
    (tmp_path / "dose_masks.md").write_text("# Dose masks\n\nbody\n")
    path = bench_beam_transport(tmp_path, quick=True)
    text = path.read_text()
    assert "python -m benchmarks.beam_transport --quick" in text
    assert "ns per voxel step" in text  # the machine's speed in the same run, beside the build times
    rows = {line.split("|")[2].strip(): line for line in text.splitlines() if line.startswith("| paper scale")}
    assert "thin lines" in rows and "beams, q = 8" in rows
    weakest = {name: float(line.split("|")[7]) for name, line in rows.items() if name in ("thin lines", "beams, q = 8")}
    assert weakest["thin lines"] < weakest["beams, q = 8"]  # the thin-line plan is short in the simulator
    margins = [line for line in text.splitlines() if line.startswith("| paper scale") and "%" in line.split("|")[2]]
    assert margins and all(line.rstrip().endswith("| yes |") for line in margins)
    spliced = (tmp_path / "dose_masks.md").read_text()
    assert spliced.startswith("# Dose masks") and START in spliced and END in spliced
    _splice(tmp_path / "dose_masks.md", f"{START}\nnew\n{END}")  # again: replaced, not repeated
    again = (tmp_path / "dose_masks.md").read_text()
    assert again.count(START) == 1 and "\nnew\n" in again and again.startswith("# Dose masks")
    assert (tmp_path / "beam_transport.png").stat().st_size > 10_000
