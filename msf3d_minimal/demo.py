"""The main job: ``python -m msf3d_minimal demo [--out outputs/demo]``.

On the committed ``data_samples`` (a tiny nuScenes-format dataset):

1. model: the pretrained tiny fusion model ``data_samples/checkpoints/tiny_fusion.pt`` (it holds
   its config). When that default file is missing the demo says so loudly and runs the same
   pipeline with the seeded, untrained tiny fusion model: its numbers are then meaningless
   (about 0), and every output says so (``"untrained": true`` in ``summary.json``). Nothing is
   made up: a missing ``--checkpoint PATH`` that the user named is an error, never this;
2. predictions for every sample of the split (default ``val``), all decoder layers from one
   forward pass -> ``results.json`` (nuScenes submission, global frame, last layer);
3. metrics: the nuScenes metric (`msf3d_minimal.eval.evaluate`) -> ``metrics_summary.json`` and
   ``metrics_details.json``, plus the paper's breakdowns (ego distance, object size, decoder
   layer) -> ``breakdowns.json``;
4. figures: BEV plot and 6-camera grid of the first sample with GT and predictions
   (`msf3d_minimal.viz`), precision-recall curves (`msf3d_minimal.eval` plots);
5. a printed metrics table and the wall time. At most a minute on a laptop CPU.

Before predicting, the demo checks that ``--out`` is writable and removes the files an earlier
demo wrote there (`DEMO_OUTPUTS`), so a folder never mixes two runs' outputs; other files stay.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from msf3d_minimal.cli import add_dataset_options, add_runtime_options
from msf3d_minimal.constants import CLASSES
from msf3d_minimal.errors import InputFileNotFoundError, add_debug_option, command_main
from msf3d_minimal.utils import atomic_write_text, check_writable_dir, seed_everything

ROOT = Path(__file__).resolve().parents[1]
DATA_SAMPLES = ROOT / "data_samples"
CHECKPOINT = DATA_SAMPLES / "checkpoints" / "tiny_fusion.pt"
SCORE_THR = 0.3  # predictions drawn in the figures (all of them are evaluated)
# every file the demo writes under --out (plots/: one PR / TP-error figure per class)
DEMO_OUTPUTS = (
    "results.json",
    "metrics_summary.json",
    "metrics_details.json",
    "breakdowns.json",
    "summary.json",
    "bev.png",
    "cameras.png",
    *(f"plots/{c}.png" for c in CLASSES),
)

UNTRAINED_BANNER = """
################################################################################
#  NO PRETRAINED CHECKPOINT: {ckpt} is missing.
#  The demo runs the real pipeline with the seeded, UNTRAINED tiny fusion model.
#  Its predictions are random and its metrics (about 0) are MEANINGLESS.
#  Train one with `python -m msf3d_minimal train ...` and pass --checkpoint.
################################################################################
"""


def find_version(dataroot: Path) -> str:
    """The one ``v1.0-*`` table folder under ``dataroot`` (error naming the folder if not one)."""
    names = sorted(p.name for p in Path(dataroot).glob("v1.0-*") if p.is_dir())
    if len(names) != 1:
        raise InputFileNotFoundError(
            f"{dataroot}: expected exactly one v1.0-* table folder, found {names or 'none'}; "
            "pass --version"
        )
    return names[0]


def load_model(checkpoint: Path, log=print, allow_untrained: bool | None = None):
    """(model, cfg, trained?) from ``checkpoint``, or the seeded untrained tiny fusion model.

    The untrained fallback (with its banner) is taken only when ``checkpoint`` is missing and
    ``allow_untrained`` is true; by default (None) that is only for the default `CHECKPOINT`,
    so a mistyped ``--checkpoint`` is an InputFileNotFoundError, not an untrained run."""
    from msf3d_minimal.checkpoint import model_from_checkpoint
    from msf3d_minimal.config import preset
    from msf3d_minimal.models import build_detector

    if Path(checkpoint).is_file():
        model, cfg = model_from_checkpoint(checkpoint)
        log(f"model: {checkpoint} ({cfg.name}/{cfg.modality})")
        return model, cfg, True
    if allow_untrained is None:
        allow_untrained = Path(checkpoint).resolve() == CHECKPOINT.resolve()
    if not allow_untrained:
        raise InputFileNotFoundError(
            f"checkpoint {checkpoint} does not exist (only the default {CHECKPOINT.name} may "
            "be missing: the demo then runs an untrained model)"
        )
    banner = UNTRAINED_BANNER.format(ckpt=checkpoint)
    log(banner)
    print(
        f"WARNING: {checkpoint} is missing: untrained model, meaningless metrics", file=sys.stderr
    )
    seed_everything(0)
    cfg = preset("tiny")
    return build_detector(cfg).eval(), cfg, False


def run_demo(
    out_dir="outputs/demo",
    dataroot=DATA_SAMPLES,
    version=None,
    split="val",
    checkpoint=CHECKPOINT,
    figures: bool = True,
    log=print,
    allow_untrained: bool | None = None,
    quiet: bool = True,
) -> dict:
    """Run the demo; returns ``summary`` (also written to ``out_dir/summary.json``).

    ``allow_untrained``: see `load_model` (default: only a missing default checkpoint falls back
    to the untrained model)."""
    from msf3d_minimal.data import NuScenesDataset
    from msf3d_minimal.eval.export import write_submission
    from msf3d_minimal.eval.io import dumps
    from msf3d_minimal.predict import predict_dataset, to_submission

    t0 = time.perf_counter()
    out_dir, dataroot = Path(out_dir), Path(dataroot)
    version = version or find_version(dataroot)
    check_writable_dir(out_dir)
    model, cfg, trained = load_model(checkpoint, log, allow_untrained)  # 1. the model

    # 2. predictions: every decoder layer from one pass
    dataset = NuScenesDataset.from_config(cfg, dataroot, version, split=split)
    dataset.check_sensor_files()
    clear_outputs(out_dir)
    dets = predict_dataset(model, dataset, range(cfg.head.num_layers), log=log, quiet=quiet)
    subs = {layer: to_submission(d, cfg) for layer, d in dets.items()}
    last = cfg.head.num_layers - 1
    write_submission(out_dir / "results.json", subs[last])

    summary, details, breakdowns = score(out_dir, dataroot, version, split, subs)  # 3. metrics
    # 4. figures, then the summary
    written = draw_figures(out_dir, dataset, dets[last], summary, details) if figures else []

    seconds = time.perf_counter() - t0
    result = {
        "untrained": not trained,
        "checkpoint": str(checkpoint) if trained else None,
        "dataroot": str(dataroot),
        "version": version,
        "split": split,
        "samples": len(dataset),
        **{k: summary[k] for k in ("nd_score", "mean_ap", "tp_errors")},
        "breakdowns": breakdowns,
        "figures": [str(p) for p in written],
        "seconds": seconds,
    }
    if not trained:
        result["note"] = "untrained model: these metrics are meaningless (see the banner)"
    atomic_write_text(out_dir / "summary.json", dumps(result))
    log(metrics_table(summary, breakdowns, trained))
    log(
        f"outputs in {out_dir}/ ({len(written)} figures); {len(dataset)} samples in {seconds:.1f} s"
    )
    return result


def score(out_dir: Path, dataroot, version: str, split: str, subs: dict) -> tuple:
    """Scores the last layer's submission of ``subs`` ({layer: submission}) and every layer's
    breakdowns; writes metrics_summary.json, metrics_details.json and breakdowns.json.
    Returns (summary, details, breakdowns)."""
    from msf3d_minimal.eval import evaluate_with_details
    from msf3d_minimal.eval.gt import gt_from_tables
    from msf3d_minimal.eval.io import dumps

    gt = gt_from_tables(dataroot, version, split)
    summary, details = evaluate_with_details(gt, subs[max(subs)])
    atomic_write_text(out_dir / "metrics_summary.json", dumps(summary))
    atomic_write_text(out_dir / "metrics_details.json", dumps(details))
    breakdowns = compute_breakdowns(gt, subs)
    atomic_write_text(out_dir / "breakdowns.json", dumps(breakdowns))
    return summary, details, breakdowns


def clear_outputs(out_dir: Path) -> list[Path]:
    """Remove the files an earlier demo wrote in ``out_dir`` (`DEMO_OUTPUTS`, nothing else),
    so that a run that fails half-way never leaves old and new outputs mixed."""
    removed = []
    for name in DEMO_OUTPUTS:
        path = Path(out_dir) / name
        if path.is_file():
            path.unlink()
            removed.append(path)
    return removed


def compute_breakdowns(gt, subs: dict) -> dict:
    """The paper's breakdowns (`msf3d_minimal.eval.breakdown`): mAP by ego distance and by
    object size of the last layer, NDS / mAP of every decoder layer."""
    from msf3d_minimal.eval import breakdown

    last = max(subs)
    layers = breakdown.evaluate_layers(gt, [subs[k] for k in sorted(subs)])
    return {
        "distance": breakdown.map_by_distance(gt, subs[last]),
        "size": breakdown.map_by_size(gt, subs[last]),
        "layer": [{"mean_ap": s["mean_ap"], "nd_score": s["nd_score"]} for s in layers],
    }


def draw_figures(out_dir: Path, dataset, dets: dict, summary: dict, details: dict) -> list:
    """BEV + 6-camera grid of the first sample (GT solid, predictions above SCORE_THR dashed),
    and per-class PR / TP-error curves; returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from msf3d_minimal import viz
    from msf3d_minimal.eval.plots import save_all

    item = dataset[0]
    det = dets[item["sample_token"]]
    pred = dict(
        pred_boxes=det["boxes"],
        pred_labels=det["labels"],
        pred_scores=det["scores"],
        score_thresh=SCORE_THR,
    )
    ax = viz.plot_bev(
        item["points"],
        item["gt_boxes"],
        item["gt_labels"],
        **pred,
        title=f"BEV {item['sample_token'][:8]}",
    )
    paths = [_save(ax.figure, out_dir / "bev.png", plt)]
    fig = viz.plot_cameras(
        item["images"], item["lidar2img"], item["gt_boxes"], item["gt_labels"], **pred
    )
    paths.append(_save(fig, out_dir / "cameras.png", plt))
    paths += [Path(p) for p in save_all(details, summary, out_dir / "plots")]
    plt.close("all")
    return paths


def _save(fig, path: Path, plt) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)  # at the figure dpi (viz.DPI)
    plt.close(fig)
    return path


def metrics_table(summary: dict, breakdowns: dict, trained: bool) -> str:
    """The metric's console table (`msf3d_minimal.eval.table`) plus the breakdowns."""
    from msf3d_minimal.eval.breakdown import layer_table
    from msf3d_minimal.eval.table import format_table

    lines = [format_table(summary), "", layer_table(breakdowns["layer"])]
    for kind in ("distance", "size"):
        lines += ["", f"| {kind} | mAP | GT boxes |", "|---|---|---|"]
        for bucket, r in breakdowns[kind].items():
            lines.append(f"| {bucket} | {r['mAP']:.4f} | {sum(r['num_gt'].values())} |")
    if not trained:
        lines += ["", "(UNTRAINED model: every number above is meaningless)"]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="msf3d demo",
        description="Main job: tiny fusion model on data_samples -> predictions -> metrics -> "
        "figures, with a printed metrics table.",
    )
    p.add_argument(
        "--out",
        default="outputs/demo",
        help="output folder (default outputs/demo); an earlier demo's files there are replaced",
    )
    add_dataset_options(p, dataroot=str(DATA_SAMPLES), version=None, split_role="split to evaluate")
    p.add_argument(
        "--checkpoint",
        default=str(CHECKPOINT),
        help="model checkpoint (a missing one is an error, except the default: then the "
        "demo runs an untrained model and says so)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    add_runtime_options(p)  # --threads (the demo runs on the CPU)
    add_debug_option(p)
    return p


def _main(args) -> int:
    run_demo(
        args.out,
        args.dataroot,
        args.version,
        args.split,
        Path(args.checkpoint),
        figures=not args.no_figures,
        quiet=args.quiet,
    )
    return 0


main = command_main("msf3d demo", build_parser, _main)
