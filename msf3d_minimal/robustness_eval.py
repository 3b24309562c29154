"""How checkpoints degrade under sensor faults: NDS / mAP per fault and level, table and plot.

``python -m msf3d_minimal robustness --checkpoint [NAME=]CKPT ... --dataroot D --version V
--split S --fault NAME=L1,L2 ... --out DIR [--max-samples N] [--seed 0]`` predicts the split
once clean and once per fault level (`msf3d_minimal.robustness.FaultedDataset` in front of
`msf3d_minimal.predict.predict_dataset`), scores each run with the package's metric
(`msf3d_minimal.eval.evaluate`) and writes into DIR:

- ``robustness.json``: {"meta", "models": {name: {checkpoint, modality, clean, faults: {fault:
  [{level, NDS, mAP, sensor_unused}]}}}}, level 0 (the clean run) first in every list;
- ``robustness.md``: the table (a row per fault level, NDS and mAP per model);
- ``robustness_nds.png``: NDS against fault level, one panel per fault, one line per model.

A fault on a sensor a model does not use (a camera fault for a LiDAR-only model) cannot change
its output: that run is not made, its row repeats the clean numbers with ``sensor_unused``.
The same seed gives every model the same faults (the draws depend on the sample token only).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from msf3d_minimal.errors import InputValueError, add_debug_option, command_main
from msf3d_minimal.robustness import FAULTS, FaultedDataset, check_fault, parse_fault

JSON_NAME, MD_NAME, PLOT_NAME = "robustness.json", "robustness.md", "robustness_nds.png"


def uses_sensor(modality: str, sensor: str) -> bool:
    """Whether a ``modality`` model reads ``sensor`` ("camera" or "lidar")."""
    from msf3d_minimal.constants import MODALITY_BRANCHES

    use_camera, use_lidar = MODALITY_BRANCHES[modality]
    return use_camera if sensor == "camera" else use_lidar


def first_samples(dataset, max_samples: int | None):
    """(the first ``max_samples`` samples of ``dataset``, all for None; their tokens), after
    checking that their sensor files exist."""
    import torch

    n = len(dataset) if max_samples is None else min(int(max_samples), len(dataset))
    dataset.check_sensor_files(range(n))  # a missing file is named before predicting
    tokens = list(dataset.sample_tokens[:n])
    return (dataset if n == len(dataset) else torch.utils.data.Subset(dataset, range(n))), tokens


def gt_of(dataroot, version: str, split: str | None, tokens: list):
    """The GroundTruth of ``split`` restricted to ``tokens`` (for ``--max-samples``)."""
    from msf3d_minimal.eval import gt_from_tables, load_gt

    gt = gt_from_tables(dataroot, version, split)
    keep = set(tokens)
    for key in ("results", "samples"):
        gt[key] = {t: v for t, v in gt[key].items() if t in keep}
    return load_gt(gt)


def score(model, cfg, dataset, gt, faults, seed: int) -> dict:
    """NDS and mAP of ``model`` on ``dataset`` with ``faults`` ([] = clean)."""
    from msf3d_minimal.eval import evaluate
    from msf3d_minimal.predict import predict_dataset, to_submission

    data = FaultedDataset(dataset, faults, seed) if faults else dataset
    dets = predict_dataset(model, data, log=lambda *a: None)[cfg.head.num_layers - 1]
    summary = evaluate(gt, to_submission(dets, cfg))
    return {"NDS": summary["nd_score"], "mAP": summary["mean_ap"]}


def run_faults(
    checkpoints: dict,
    dataroot,
    version: str,
    split: str | None,
    faults: dict,
    seed: int = 0,
    max_samples: int | None = None,
    map_location="cpu",
    log=print,
    quiet: bool = True,
) -> dict:
    """The robustness result (module docstring) of ``checkpoints`` ({name: path}) under
    ``faults`` ({fault: [levels]}); every checkpoint and fault is checked before predicting."""
    from msf3d_minimal.data import NuScenesDataset
    from msf3d_minimal.miniature import load_models
    from msf3d_minimal.utils import progress

    if not faults:
        raise InputValueError("give at least one --fault NAME=LEVEL[,LEVEL...]")
    faults = {f: sorted({0.0, *(check_fault(f, lv) for lv in lvs)}) for f, lvs in faults.items()}
    models = load_models(checkpoints, map_location)
    data = {}
    for name, (_, cfg) in models.items():
        full = NuScenesDataset.from_config(cfg, dataroot, version, split, keep_ring=True)
        data[name] = first_samples(full, max_samples)
    tokens = data[name][1]
    gt = gt_of(dataroot, version, split, tokens)
    runs = len(models) * (1 + sum(lv != 0 for levels in faults.values() for lv in levels))
    bar = progress(total=runs, desc="robustness", quiet=quiet)
    out = {"models": {}}
    for name, (model, cfg) in models.items():
        dataset = data[name][0]
        t0 = time.perf_counter()
        clean = score(model, cfg, dataset, gt, [], seed)
        bar.update()
        log(f"{name} ({cfg.modality}): clean NDS {clean['NDS']:.4f} mAP {clean['mAP']:.4f}")
        rows = fault_rows(model, cfg, dataset, gt, faults, clean, seed, name, bar, log)
        out["models"][name] = {
            "checkpoint": str(checkpoints[name]),
            "modality": cfg.modality,
            "clean": clean,
            "faults": rows,
            "seconds": time.perf_counter() - t0,
        }
    bar.close()
    out["meta"] = {"dataroot": str(dataroot), "version": version, "split": split,
                   "num_samples": len(tokens), "seed": int(seed), "faults": faults}  # fmt: skip
    return out


def fault_rows(model, cfg, dataset, gt, faults: dict, clean: dict, seed, name, bar, log) -> dict:
    """{fault: [{"level", "NDS", "mAP", ..., "sensor_unused"}]} of one model: level 0 and the
    faults of a sensor the model does not use are its ``clean`` result (not predicted again)."""
    rows = {}
    for fault, levels in faults.items():
        rows[fault] = []
        unused = not uses_sensor(cfg.modality, FAULTS[fault].sensor)
        for level in levels:
            if level == 0 or unused:
                res = clean
            else:
                res = score(model, cfg, dataset, gt, [(fault, level)], seed)
            rows[fault].append({"level": level, **res, "sensor_unused": unused})
            if level != 0:
                bar.update()
                log(f"{name} {fault}={level:g}: NDS {res['NDS']:.4f} mAP {res['mAP']:.4f}"
                    + (" (sensor not used: clean)" if unused else ""))  # fmt: skip
    return rows


# ---------------------------------------------------------------------------------------
# Table and plot
# ---------------------------------------------------------------------------------------


def _f(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def format_markdown(result: dict) -> str:
    """The table: a clean row, then a row per fault level; NDS and mAP of every model."""
    names = list(result["models"])
    header = ["fault", "level"] + [f"{n} {m}" for n in names for m in ("NDS", "mAP")]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    clean = [_f(result["models"][n]["clean"][m]) for n in names for m in ("NDS", "mAP")]
    lines.append("| clean | 0 | " + " | ".join(clean) + " |")
    for fault in result["meta"]["faults"]:
        by_model = [result["models"][n]["faults"][fault] for n in names]
        for i, row in enumerate(by_model[0]):
            if row["level"] == 0:
                continue
            cells = []
            for rows in by_model:
                mark = "*" if rows[i]["sensor_unused"] else ""
                cells += [_f(rows[i]["NDS"]) + mark, _f(rows[i]["mAP"]) + mark]
            lines.append(f"| {fault} | {row['level']:g} | " + " | ".join(cells) + " |")
    meta = result["meta"]
    lines += ["", f"{meta['num_samples']} samples of {meta['version']} split {meta['split']!r}, "
              f"fault seed {meta['seed']}; * = the fault is on a sensor the model does not use "
              "(clean numbers)."]  # fmt: skip
    return "\n".join(lines)


def plot_nds(result: dict):
    """NDS against level, one panel per fault, one line per model (matplotlib Figure)."""
    from msf3d_minimal import viz

    faults = list(result["meta"]["faults"])
    ncols = min(len(faults), 4)
    nrows = -(-len(faults) // ncols)
    fig, axes = viz.subplots(nrows, ncols, squeeze=False, sharey=True)
    colors = {name: f"C{i}" for i, name in enumerate(result["models"])}
    for ax, fault in zip(axes.flat, faults):
        for name, res in result["models"].items():
            rows = res["faults"][fault]
            style = "o--" if rows[-1]["sensor_unused"] else "o-"  # dashed: the clean score
            x, y = [r["level"] for r in rows], [r["NDS"] for r in rows]
            ax.plot(x, y, style, color=colors[name], label=name)
        ax.set(title=fault, xlabel=FAULTS[fault].level_text, ylabel="NDS")
        ax.set_ylim(bottom=0)
    fig.suptitle("NDS under sensor faults (dashed: the model does not use that sensor)")
    for ax in list(axes.flat)[len(faults) :]:
        ax.set_visible(False)
    viz.legend_outside(axes.flat[ncols - 1])
    return fig


def write_outputs(result: dict, out_dir) -> list:
    """robustness.json, robustness.md and robustness_nds.png in ``out_dir`` (atomically)."""
    import io

    import matplotlib.pyplot as plt

    from msf3d_minimal.miniature import to_json  # NaN -> null
    from msf3d_minimal.utils import atomic_write_bytes, atomic_write_text

    out_dir = Path(out_dir)
    atomic_write_text(out_dir / JSON_NAME, to_json(result))
    atomic_write_text(out_dir / MD_NAME, format_markdown(result) + "\n")
    fig = plot_nds(result)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(out_dir / PLOT_NAME, buf.getvalue())
    return [out_dir / n for n in (JSON_NAME, MD_NAME, PLOT_NAME)]


# ---------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from msf3d_minimal.cli import add_dataset_options, add_runtime_options

    width = max(map(len, FAULTS))
    listing = "\n".join(f"  {n:<{width}}  {s.level_text}; default levels "
                        f"{','.join(map(str, s.default_levels))}" for n, s in FAULTS.items())  # fmt: skip
    p = argparse.ArgumentParser(
        prog="msf3d robustness",
        description="NDS / mAP of checkpoints under sensor faults (level 0 = clean), as a JSON "
        "and markdown table and a plot of NDS against fault level.",
        epilog=f"faults (--fault NAME=L1,L2 or NAME for the defaults):\n{listing}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    for flag, metavar, text in (
        ("--checkpoint", "[NAME=]PATH", "a model to score (NAME labels it, default the file stem)"),
        ("--fault", "NAME=L1,L2", "a fault and its levels"),
    ):
        p.add_argument(
            flag, action="append", required=True, metavar=metavar, help=f"{text}; repeatable"
        )
    add_dataset_options(p)
    p.add_argument("--out", required=True, help="folder for the JSON, markdown and plot")
    p.add_argument("--seed", type=int, default=0, help="seed of the faults' random draws")
    p.add_argument("--max-samples", type=int, default=None,
                   help="score only the first N samples of the split (quick runs)")  # fmt: skip
    add_runtime_options(p, devices=("cpu", "cuda"), default_device="cpu")
    add_debug_option(p)
    return p


def _main(args) -> int:
    from msf3d_minimal.cli import named_checkpoints
    from msf3d_minimal.utils import check_writable_dir

    if args.max_samples is not None and args.max_samples < 1:
        raise InputValueError(f"--max-samples must be >= 1, got {args.max_samples}")
    if args.seed < 0:
        raise InputValueError(f"--seed must be >= 0, got {args.seed}")
    checkpoints, faults = named_checkpoints(args.checkpoint), {}
    for text in args.fault:
        name, levels = parse_fault(text)
        if name in faults:
            raise InputValueError(f"--fault {name} is given twice; list its levels in one")
        faults[name] = levels
    check_writable_dir(args.out)

    def log(*a):
        if not args.quiet:
            print(*a, file=sys.stderr)

    result = run_faults(checkpoints, args.dataroot, args.version, args.split, faults, args.seed,
                        args.max_samples, args.device, log, args.quiet)  # fmt: skip
    paths = write_outputs(result, args.out)
    print(format_markdown(result))
    print(f"\nwrote {', '.join(str(p) for p in paths)}")
    return 0


main = command_main("msf3d robustness", build_parser, _main)
