"""The stored figures of the lessons read on a projector: sizes and colorbars.

nbval compares text outputs, not images, so the figure rules of `msf3d_minimal.viz` (which
`viz.check_figure` asserts inside some lessons) are checked here over every stored PNG:
a figure with several panels is at least `viz.MIN_WIDE_PX` wide, any figure is large enough
to read, and a cell that picks a colour map draws a colorbar (or runs `viz.check_figure`,
which refuses a colour map without one).
"""

from __future__ import annotations

import base64
import json
import re
import struct
from pathlib import Path

import pytest

from msf3d_minimal import viz

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("[0-9][0-9]_*.ipynb"))
MIN_SINGLE_PX = 380  # one panel: a BEV or a bar chart at least this many pixels on each side

# the calls that make a figure of exactly one panel
ONE_PANEL = (
    re.compile(r"subplots\(\s*1\s*,\s*1\s*[,)]"),  # subplots(1, 1, ...)
    re.compile(r"subplots\(\s*(?:height|width)\s*="),  # subplots(height=...): 1 x 1 by default
    re.compile(r"subplots\(\s*\)"),
)
ANY_FIGURE = re.compile(r"subplots\(|subplot_mosaic\(|plt\.figure\(|add_subplot\(")


def png_size(data: str) -> tuple[int, int]:
    """(width, height) in pixels from a base64 PNG's IHDR chunk."""
    raw = base64.b64decode(data)
    assert raw[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    return struct.unpack(">II", raw[16:24])


def stored_figures(path: Path):
    """(cell index, source, width, height) of every PNG output of a notebook."""
    nb = json.loads(path.read_text())
    for i, cell in enumerate(nb["cells"]):
        for out in cell.get("outputs", []):
            if "image/png" in out.get("data", {}):
                yield i, "".join(cell["source"]), *png_size(out["data"]["image/png"])


def single_panel(source: str) -> bool:
    """True when the cell's only figure is made by a one-panel call (or by a plotting helper
    of the package that draws one axes when no ``ax`` is given)."""
    makers = ANY_FIGURE.findall(source)
    if not makers:
        return "plot_bev(" in source and "ax=" not in source
    return len(makers) == 1 and any(p.search(source) for p in ONE_PANEL)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_stored_figures_are_wide_enough(path):
    problems = []
    for i, source, w, h in stored_figures(path):
        need = MIN_SINGLE_PX if single_panel(source) else viz.MIN_WIDE_PX
        if w < need or min(w, h) < MIN_SINGLE_PX // 2:
            problems.append(f"cell {i}: {w} x {h} px (at least {need} px wide)")
    assert not problems, f"{path.name}: " + "; ".join(problems)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_a_colour_map_comes_with_a_colorbar(path):
    problems = []
    for i, source, _, _ in stored_figures(path):
        if re.search(r"\bcmap\s*=", source) and not re.search(r"colorbar|check_figure", source):
            problems.append(f"cell {i} uses a colour map without a colorbar")
    assert not problems, f"{path.name}: " + "; ".join(problems)


def test_the_rules_see_a_narrow_multi_panel_figure():
    assert not single_panel("fig, axes = viz.subplots(1, 3, height=4.0)")
    assert single_panel("fig, ax = viz.subplots(1, 1, height=3.8)")
    assert single_panel("fig, ax = viz.subplots(height=3.8)")
    assert single_panel("viz.plot_bev(points, boxes, labels)")
    assert not single_panel("f, a = viz.subplots(1, 1)\ng, b = viz.subplots(1, 1)")
    assert png_size(
        base64.b64encode(b"\x89PNG\r\n\x1a\n" + b"\0\0\0\rIHDR" + struct.pack(">II", 640, 480))
    ) == (640, 480)
