"""The console table of a metrics summary (the numbers the official tool prints, one table)."""

from __future__ import annotations

import math

ERR_NAMES = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE",
             "attr_err": "mAAE"}  # fmt: skip
_COLS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")


def _f(x: float, digits: int = 3) -> str:
    return "nan" if isinstance(x, float) and math.isnan(x) else f"{x:.{digits}f}"


def format_table(summary: dict) -> str:
    """Markdown table: headline (mAP, the five mTPE, NDS), then AP and TP errors per class."""
    lines = [
        "| mAP | " + " | ".join(ERR_NAMES[m] for m in _COLS) + " | NDS |",
        "|---" * 7 + "|",
        f"| {_f(summary['mean_ap'], 4)} | "
        + " | ".join(_f(summary["tp_errors"][m], 4) for m in _COLS)
        + f" | {_f(summary['nd_score'], 4)} |",
        "",
        "| class | AP | ATE | ASE | AOE | AVE | AAE |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, ap in summary["mean_dist_aps"].items():
        tp = summary["label_tp_errors"][name]
        lines.append(f"| {name} | {_f(ap)} | " + " | ".join(_f(tp[m]) for m in _COLS) + " |")
    if "note" in summary:
        lines += ["", f"note: {summary['note']}"]
    return "\n".join(lines)
