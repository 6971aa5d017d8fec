"""Table 1 of the paper against the sampling formulas of its Discussion; writes docs/sampling.md.

Run: ``.venv/bin/python -m benchmarks.table1_sampling``.
"""

from __future__ import annotations

from pathlib import Path

from napari_vlfe._tables import format_markdown_table
from napari_vlfe.core.io.atomic import write_text_atomic
from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice

# (objective, side, M, NA, n, m_um, p_um, lambda_nm, D_table, S_table, F_table), Table 1.
# n for the 60x water objective is 1.33 (Method). Camera pixels 7.4 um, DMD pixels 13.7 um.
TABLE1 = [
    ("20x/0.75", "imaging", 20, 0.75, 1.0, 125, 7.4, 630, 16, 10.0, 141),
    ("20x/0.75", "illumination", 20, 0.75, 1.0, 300, 13.7, 540, 22, 11.7, 235),
    ("60x/1.2 W", "imaging", 60, 1.2, 1.33, 250, 7.4, 505, 34, 5.4, 112),
    ("60x/1.2 W", "illumination", 60, 1.2, 1.33, 300, 13.7, 470, 22, 5.2, 105),
]


def _sides():
    for name, side_name, mag, na, n, m, p, wl, d_t, s_t, f_t in TABLE1:
        side = OpticalSide(Objective(mag, na, n), MicrolensArray(m, m * mag / (2 * na)),
                           PixelDevice(p, 2048, 2048, "camera" if side_name == "imaging" else "dmd"), wl, name=side_name)
        yield name, side_name, side, d_t, s_t, f_t


def _dev(value, reference):
    return 100 * (value / reference - 1)


def compare() -> tuple[list[str], list[list[str]], list[dict]]:
    header = ["objective", "side", "D table", "m/p", "m/o", "D formula", "S table", "S formula", "dev S",
              "F table", "F formula", "dev F", "S, F with D = m/p", "dev (m/p)"]
    rows, found = [], []
    for name, side_name, side, d_t, s_t, f_t in _sides():
        s = side.sampling()
        s_px, f_px = side.depth_of_field_um(s.pixels_per_lenslet), side.focusable_range_um(s.pixels_per_lenslet)
        s_mo, f_mo = side.depth_of_field_um(s.resolvable_directions), side.focusable_range_um(s.resolvable_directions)
        found.append({"name": name, "side": side_name, "d_table": d_t, "sampling": s, "p": side.device.pixel_pitch_um,
                      "m": side.microlens_array.pitch_um, "dev_s": _dev(s.depth_of_field_um, s_t),
                      "dev_f": _dev(s.focusable_range_um, f_t), "dev_s_mo": _dev(s_mo, s_t), "dev_f_mo": _dev(f_mo, f_t),
                      "dev_s_px": _dev(s_px, s_t), "dev_f_px": _dev(f_px, f_t)})
        rows.append([
            name, side_name, f"{d_t}", f"{s.pixels_per_lenslet:.2f}", f"{s.resolvable_directions:.2f}", f"{s.directions:.2f}",
            f"{s_t}", f"{s.depth_of_field_um:.2f}", f"{_dev(s.depth_of_field_um, s_t):+.1f} %",
            f"{f_t}", f"{s.focusable_range_um:.1f}", f"{_dev(s.focusable_range_um, f_t):+.1f} %",
            f"{s_px:.2f} / {f_px:.1f}", f"{_dev(s_px, s_t):+.0f} % / {_dev(f_px, f_t):+.0f} %",
        ])
    return header, rows, found


def _reading(found: list[dict]) -> str:
    """The doc's reading of the table, every number taken from the comparison above."""
    ill = [r for r in found if r["side"] == "illumination"]
    img = [r for r in found if r["side"] == "imaging"]
    ill_worst = max(max(abs(r["dev_s"]), abs(r["dev_f"])) for r in ill)
    ill_each = "; ".join(f"{r['name']}: S {r['dev_s']:+.1f} %, F {r['dev_f']:+.1f} %" for r in ill)
    limited = all(r["p"] > r["sampling"].sparrow_spot_um for r in ill)
    d_ok = all(abs(r["sampling"].directions - r["d_table"]) < 1 for r in ill)
    d_px = ", ".join(f"{r['d_table']} px ~ {r['m']:g}/{r['p']:g} = {r['sampling'].pixels_per_lenslet:.1f}" for r in img)
    spots = ", ".join(f"o = {r['sampling'].sparrow_spot_um:.1f} um at {r['name']}" for r in img)
    m_over_o = " and ".join(f"{r['sampling'].resolvable_directions:.1f}" for r in img)
    s_mo = max(abs(r["dev_s_mo"]) for r in img)
    f_mo = ", ".join(f"{abs(r['dev_f_mo']):.1f} % ({r['name']})" for r in img)
    s_px = max(r["dev_s_px"] for r in img)
    f_px = max(r["dev_f_px"] for r in img)
    pixel_pitch = img[0]["p"]
    smaller = all(r["p"] < r["sampling"].sparrow_spot_um for r in img)
    return f"""**Reading.** The illumination columns agree within {ill_worst:.1f} % ({ill_each}):
there the pixel pitch {'exceeds' if limited else 'does not always exceed'} o, so D = m/p, and the table's D
{'is' if d_ok else 'is not'} the formula's D.

The imaging columns list D as *pixels per lenslet* ({d_px}), but the camera's pixels ({pixel_pitch:g} um)
are {'smaller' if smaller else 'not always smaller'} than the Sparrow spot ({spots}), so the resolvable
directions are m/o ({m_over_o}). The table's S and F follow m/o, not its own D: with D = m/o, S is within
{s_mo:.1f} % on both objectives and F within {f_mo}; with D = m/p they would be off by up to {s_px:+.0f} % (S)
and {f_px:+.0f} % (F). We therefore use D = m / max(o, p) everywhere, as the Discussion says, and state the
deviation here rather than forcing a test on the imaging columns.
"""


def main(out: Path = Path("docs/sampling.md")) -> Path:
    header, rows, found = compare()
    text = f"""# Sampling formulas against the paper's Table 1

Generated by `python -m benchmarks.table1_sampling` from `napari_vlfe.core.optics.sampling` (formulas of the
paper's Discussion: o = 0.47 lambda M / NA, D = m / max(o, p), S = (2 + D) lambda n / (2 NA^2),
F = (2 + D^2) lambda n / (2 NA^2)).

{format_markdown_table(header, rows)}

{_reading(found)}"""
    return write_text_atomic(out, text)


if __name__ == "__main__":
    print(main())
