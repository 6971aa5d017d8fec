"""Plain-text and Markdown tables shared by the CLI, the demo report and the widgets."""

from __future__ import annotations

from napari_vlfe.core.optics.sampling import OpticalSetup


def sampling_rows(setup: OpticalSetup) -> tuple[list[str], list[list[str]]]:
    """Header and rows: one row per quantity, one column per side."""
    sides = setup.sides()
    per_side = [side.sampling().as_rows() for side in sides]
    header = ["quantity"] + [side.name for side in sides] + ["meaning"]
    rows = []
    for i, (quantity, _, meaning) in enumerate(per_side[0]):
        rows.append([quantity] + [values[i][1] for values in per_side] + [meaning])
    return header, rows


def format_text_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(str(r[i])) for r in [header] + rows) for i in range(len(header))]
    line = "  ".join("-" * w for w in widths)
    out = ["  ".join(str(h).ljust(w) for h, w in zip(header, widths)), line]
    out += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(out)


def format_markdown_table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def sampling_table_text(setup: OpticalSetup) -> str:
    return format_text_table(*sampling_rows(setup))
