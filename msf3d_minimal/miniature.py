"""The paper in miniature: MSF3DDETR's analysis tables for a set of checkpoints.

``analyse({"fusion": "tiny_fusion.pt", ...}, dataroot, version, split)`` predicts every sample
of the split once per checkpoint and scores it with this package's metric
(`msf3d_minimal.eval.evaluate`, the official nuScenes metric; breakdowns from
`msf3d_minimal.eval.breakdown`). For each checkpoint it returns:

- ``metrics``: the modality table row (NDS, mAP and the five TP errors, last decoder layer);
- ``ap_per_class``: AP of each of the 10 classes (mean over the 4 matching thresholds);
- ``map_by_distance``: mAP by x-y distance from the ego pose, 0-20, 20-30 and >= 30 m;
- ``map_by_size``: mAP of small / large boxes (longer edge below / at least 4 m, the paper's
  split);
- ``per_layer``: NDS and mAP of every decoder layer, from the same forward pass;
- ``queries``: NDS and mAP when only the first N object queries are used at inference.

The query experiment differs from the paper's: the paper trains one model per query count
(its query ablation); here one trained model is cut down at inference (`with_queries` keeps
the first N rows of its query embedding), which is cheaper but measures something else: how
much a model trained with Q queries relies on all of them.

Cost: the backbones run once per sample and checkpoint; the decoder runs once more for every
smaller query count on the same features (`predict_with_queries`).
``python -m msf3d_minimal miniature --checkpoint NAME=PATH ... --dataroot D --version V
--split S --out results.json`` writes the result as JSON and prints the markdown tables
(`format_tables`).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import numbers
import sys
import time

import torch

from msf3d_minimal.constants import CLASSES, MODALITIES
from msf3d_minimal.errors import InputValueError, add_debug_option, command_main
from msf3d_minimal.eval.breakdown import (
    DISTANCE_EDGES,
    SIZE_THRESHOLD,
    ap_per_class,
    evaluate_layers,
    map_by_distance,
    map_by_size,
)
from msf3d_minimal.eval.table import ERR_NAMES

QUERIES = (100, 200, 300)  # default query counts of the inference-time query experiment
TP_KEYS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
METRIC_KEYS = ("NDS", "mAP") + tuple(ERR_NAMES[k] for k in TP_KEYS)

# The paper's published numbers (nuScenes val); every entry says where it comes from.
PAPER = {
    "modality": {
        "fusion": {
            "method": "MSF3DDETR (voxel, R101)",
            "NDS": 0.667, "mAP": 0.606, "mATE": 0.334, "mASE": 0.258, "mAOE": 0.288,
            "mAVE": 0.283, "mAAE": 0.193,
        },
        "camera": {"method": "DETR3D (camera only)", "NDS": 0.434, "mAP": 0.349},
        "lidar": {"method": "Object DGCNN (LiDAR only)", "NDS": 0.661, "mAP": 0.587},
        "source": "the paper's comparison with single-sensor methods (nuScenes val)",
    },
    "map_by_distance": {
        "camera": {"0-20": 0.479, "30-inf": 0.103},
        "lidar": {"0-20": 0.732, "30-inf": 0.303},
        "fusion": {"0-20": 0.738, "30-inf": 0.333},
        "source": "the paper's distance breakdown (mAP; 20-30 m not quoted here)",
    },
    "per_layer_nds": {
        "fusion": [0.607, 0.640, 0.658, 0.665, 0.667, 0.667],
        "source": "the paper's per-layer ablation (NDS of decoder layers 0..5)",
    },
    "queries_map": {
        "fusion": {300: 0.587, 600: 0.595, 900: 0.606, 1000: 0.591},
        "source": "the paper's query ablation (mAP; one model retrained per query count)",
    },
    "size_threshold": SIZE_THRESHOLD,  # the paper's small / large split: longer edge 4 m
}  # fmt: skip
PAPER_LABEL = {"fusion": "fusion", "camera": "camera only", "lidar": "LiDAR only"}


# ---------------------------------------------------------------------------------------
# Fewer queries at inference
# ---------------------------------------------------------------------------------------


def num_queries(model) -> int:
    """Number of object queries of ``model`` (rows of its query embedding)."""
    return int(model.head.query_embedding.num_embeddings)


def check_queries(model, n) -> None:
    """InputValueError unless ``n`` is an integer in 1..Q (Q: the queries of ``model``)."""
    q = num_queries(model)
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or not 1 <= n <= q:
        raise InputValueError(
            f"query count {n!r} must be an integer in 1..{q}: the model has {q} queries, and "
            "a copy can keep only some of them (more would need retraining)"
        )


def with_queries(model, n: int):
    """A copy of ``model`` whose decoder uses only its first ``n`` object queries.

    The copy's query embedding holds the first ``n`` rows of the original's (positional and
    content parts alike) and its ``cfg.head.num_queries`` is ``n``; the original model is left
    untouched. InputValueError when ``n`` is not in 1..Q (Q: the model's queries). The paper
    instead retrains one model per query count; this is an inference-time cut, not that."""
    check_queries(model, n)
    n = int(n)
    small = copy.deepcopy(model)
    old = model.head.query_embedding
    emb = torch.nn.Embedding(n, old.embedding_dim).to(old.weight.device, old.weight.dtype)
    with torch.no_grad():
        emb.weight.copy_(old.weight[:n])
    small.head.query_embedding = emb
    small.cfg = copy.deepcopy(model.cfg)
    small.cfg.head.num_queries = n
    return small


@torch.no_grad()
def predict_with_queries(model, dataset, queries=(), log=print) -> tuple[dict, dict]:
    """Predict every sample of ``dataset`` once: all decoder layers of ``model``, and the last
    layer of `with_queries` copies for each count in ``queries`` on the same backbone features.

    Returns (per_layer, per_query): ``per_layer`` is what
    ``predict_dataset(model, dataset, layers=range(L))`` returns ({layer: {sample_token:
    detection + lidar2ego, ego2global}}); ``per_query`` is {n: {sample_token: detection}} of
    the last layer with the first ``n`` queries (n = Q is the full model's last layer)."""
    from msf3d_minimal.distributed import to_device
    from msf3d_minimal.predict import decode_layers, ordered_loader, with_poses

    model.eval()
    q = num_queries(model)
    for n in queries:
        check_queries(model, n)
    queries = [int(n) for n in queries]
    copies = {n: with_queries(model, n).eval() for n in queries if n != q}
    device = next(model.parameters()).device
    layers = range(model.cfg.head.num_layers)
    per_layer: dict = {}
    per_query: dict = {n: {} for n in queries}
    t0 = time.perf_counter()
    for batch in ordered_loader(dataset):
        batch = to_device(batch, device)
        feats = model.extract_features(batch)  # the backbones run once per sample
        runs = {None: decode_layers(model, model.head(**feats), batch, layers)}
        for n, small in copies.items():
            runs[n] = decode_layers(small, small.head(**feats), batch, (-1,))
        for key, by_layer in runs.items():
            for layer, dets in by_layer.items():
                for i, det in enumerate(dets):
                    det = with_poses(det, batch, i)
                    token = det["sample_token"]
                    if key is None:
                        per_layer.setdefault(layer, {})[token] = det
                        if layer == len(layers) - 1 and q in per_query:
                            per_query[q][token] = det
                    else:
                        per_query[key][token] = det
    log(f"predicted {len(dataset)} samples ({len(copies)} smaller query sets) in "
        f"{time.perf_counter() - t0:.1f} s")  # fmt: skip
    return per_layer, per_query


# ---------------------------------------------------------------------------------------
# The tables
# ---------------------------------------------------------------------------------------


def metrics_row(summary: dict) -> dict:
    """{NDS, mAP, mATE, mASE, mAOE, mAVE, mAAE} of a metrics summary."""
    row = {"NDS": summary["nd_score"], "mAP": summary["mean_ap"]}
    row.update({ERR_NAMES[k]: summary["tp_errors"][k] for k in TP_KEYS})
    return row


def _bucket(b: dict) -> dict:
    return {"mAP": b["mAP"], "num_gt": int(sum(b["num_gt"].values()))}


def load_models(checkpoints: dict, map_location="cpu") -> dict:
    """{name: (model, cfg)} of ``checkpoints`` ({name: path}); InputValueError on an empty
    dict, the loader's errors (naming the file) on a missing or foreign checkpoint."""
    from msf3d_minimal.checkpoint import model_from_checkpoint

    if not checkpoints:
        raise InputValueError("give at least one checkpoint (NAME=PATH)")
    return {name: model_from_checkpoint(path, map_location) for name, path in checkpoints.items()}


def analyse_model(model, cfg, dataset, gt, queries=QUERIES, log=print) -> dict:
    """The tables of one model on ``dataset`` (a `NuScenesDataset`) against ``gt`` (a
    `GroundTruth` of the same split). See the module docstring for the keys."""
    from msf3d_minimal.predict import to_submission

    t0 = time.perf_counter()
    for n in queries:  # refuse a bad count before predicting
        check_queries(model, n)
    per_layer, per_query = predict_with_queries(model, dataset, queries, log)
    layers = sorted(per_layer)
    summaries = evaluate_layers(gt, [to_submission(per_layer[layer], cfg) for layer in layers])
    last = to_submission(per_layer[layers[-1]], cfg)
    query_rows = []
    for n in queries:
        s = evaluate_layers(gt, [to_submission(per_query[n], cfg)])[0]
        query_rows.append({"num_queries": n, "NDS": s["nd_score"], "mAP": s["mean_ap"]})
    return {
        "modality": cfg.modality,
        "num_queries": num_queries(model),
        "num_layers": len(layers),
        "num_samples": len(dataset),
        "metrics": metrics_row(summaries[-1]),
        "ap_per_class": ap_per_class(summaries[-1]),
        "map_by_distance": {k: _bucket(b) for k, b in map_by_distance(gt, last).items()},
        "map_by_size": {k: _bucket(b) for k, b in map_by_size(gt, last).items()},
        "per_layer": [
            {"layer": layer, "NDS": s["nd_score"], "mAP": s["mean_ap"]}
            for layer, s in zip(layers, summaries)
        ],
        "queries": query_rows,
        "seconds": time.perf_counter() - t0,
    }


def analyse(
    checkpoints: dict,
    dataroot,
    version: str,
    split: str | None,
    queries=QUERIES,
    log=print,
    map_location="cpu",
) -> dict:
    """The paper's analysis tables for ``checkpoints`` ({name: path}) on one split.

    Every checkpoint is loaded (and its query counts checked) before any prediction, so a
    bad file or count fails at once. Returns {"meta": {dataroot, version, split, num_samples,
    queries, distance_edges, size_threshold}, "models": {name: `analyse_model` dict +
    ``checkpoint``}}."""
    from msf3d_minimal.data import NuScenesDataset
    from msf3d_minimal.eval import gt_from_tables, load_gt

    queries = tuple(queries)
    models = load_models(checkpoints, map_location)
    for name, (model, _) in models.items():
        for n in queries:
            try:
                check_queries(model, n)
            except InputValueError as e:
                raise InputValueError(f"checkpoint {name}={checkpoints[name]}: {e}") from None
    gt = load_gt(gt_from_tables(dataroot, version, split))
    out = {"meta": {}, "models": {}}
    for name, (model, cfg) in models.items():
        dataset = NuScenesDataset.from_config(cfg, dataroot, version, split=split)
        dataset.check_sensor_files()
        log(f"{name}: {cfg.modality}, {num_queries(model)} queries, {len(dataset)} samples")
        res = analyse_model(model, cfg, dataset, gt, queries, log)
        out["models"][name] = {"checkpoint": str(checkpoints[name]), **res}
    out["meta"] = {
        "dataroot": str(dataroot),
        "version": version,
        "split": split,
        "num_samples": len(gt.tokens),
        "queries": list(queries),
        "distance_edges": [e if math.isfinite(e) else None for e in DISTANCE_EDGES],
        "size_threshold": SIZE_THRESHOLD,
    }
    return out


# ---------------------------------------------------------------------------------------
# Markdown
# ---------------------------------------------------------------------------------------


def _f(x, digits: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def bucket_label(key: str) -> str:
    """A distance bucket's key as a label: "0-20" -> "0-20 m", "30-inf" -> ">= 30 m"."""
    lo, _, hi = key.partition("-")
    return f">= {lo} m" if hi == "inf" else f"{lo}-{hi} m"


def _table(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def format_tables(results: dict, digits: int = 3) -> dict:
    """Markdown tables of an `analyse` result: {"modality", "ap_per_class", "distance",
    "size", "layers", "queries"} -> table text (one column or row per model)."""
    models = results["models"]
    names = list(models)
    f = lambda x: _f(x, digits)  # noqa: E731
    tables = {
        "modality": _table(
            ["model", "modality", *METRIC_KEYS],
            [[n, m["modality"], *(f(m["metrics"][k]) for k in METRIC_KEYS)] for n, m in models.items()],
        ),
        "ap_per_class": _table(
            ["class", *names], [[c, *(f(models[n]["ap_per_class"][c]) for n in names)] for c in CLASSES]
        ),
    }  # fmt: skip
    buckets = list(next(iter(models.values()))["map_by_distance"])
    tables["distance"] = _table(
        ["model", *(f"mAP {bucket_label(b)}" for b in buckets)],
        [[n, *(f(m["map_by_distance"][b]["mAP"]) for b in buckets)] for n, m in models.items()],
    )
    tables["size"] = _table(
        ["model", f"mAP small (< {SIZE_THRESHOLD:g} m)", f"mAP large (>= {SIZE_THRESHOLD:g} m)"],
        [[n, f(m["map_by_size"]["small"]["mAP"]), f(m["map_by_size"]["large"]["mAP"])]
         for n, m in models.items()],
    )  # fmt: skip
    num_layers = max(m["num_layers"] for m in models.values())
    tables["layers"] = _table(
        ["model", *(f"layer {i}" for i in range(num_layers))],
        [[f"{n} NDS / mAP", *(f"{f(r['NDS'])} / {f(r['mAP'])}" for r in m["per_layer"])]
         for n, m in models.items()],
    )  # fmt: skip
    tables["queries"] = _table(
        ["model", *(f"{r['num_queries']} queries" for r in models[names[0]]["queries"])],
        [[f"{n} NDS / mAP", *(f"{f(r['NDS'])} / {f(r['mAP'])}" for r in m["queries"])]
         for n, m in models.items()],
    )  # fmt: skip
    return tables


TITLES = {
    "modality": "Modality table (last decoder layer)",
    "ap_per_class": "AP per class",
    "distance": "mAP by ego distance",
    "size": "mAP by size (longer box edge)",
    "layers": "NDS / mAP per decoder layer",
    "queries": "NDS / mAP with the first N queries at inference (not retrained, unlike the paper)",
}


def format_markdown(results: dict, digits: int = 3) -> str:
    """All tables of `format_tables` under ``###`` headings, one markdown text."""
    meta = results.get("meta", {})
    head = f"{meta.get('num_samples', '?')} samples of {meta.get('dataroot', '?')} " \
        f"({meta.get('version', '?')}, split {meta.get('split')})"  # fmt: skip
    parts = [head]
    for key, text in format_tables(results, digits).items():
        parts += [f"### {TITLES[key]}", text]
    return "\n\n".join(parts)


def models_by_modality(results: dict) -> dict:
    """{modality: name} of the first model of each modality in an `analyse` result."""
    out: dict = {}
    for name, m in results["models"].items():
        out.setdefault(m["modality"], name)
    return out


def paper_tables(results: dict, digits: int = 3) -> dict:
    """Markdown tables of an `analyse` result side by side with `PAPER` (nuScenes val):
    {"modality", "distance", "layers", "queries"}; each row says whose number it is. A model
    is paired with the paper's method of its modality (fusion: MSF3DDETR, camera: DETR3D,
    LiDAR: Object DGCNN) in the modality table, with the paper's model of the same sensors
    elsewhere; "-" where the paper gives no number (or none is quoted here)."""
    models, by_mod = results["models"], models_by_modality(results)
    f = lambda x: _f(x, digits)  # noqa: E731
    order = [m for m in MODALITIES if m in by_mod]
    rows = []
    for mod in order:
        m, p = models[by_mod[mod]], PAPER["modality"][mod]
        rows.append([f"{by_mod[mod]} (this package)", *(f(m["metrics"][k]) for k in METRIC_KEYS)])
        rows.append([f"paper: {p['method']}", *(f(p.get(k)) for k in METRIC_KEYS)])
    tables = {"modality": _table(["model", *METRIC_KEYS], rows)}
    rows = []
    for mod in order:
        d, p = models[by_mod[mod]]["map_by_distance"], PAPER["map_by_distance"][mod]
        rows.append([f"{by_mod[mod]} (this package)", *(f(d[k]["mAP"]) for k in d)])
        rows.append([f"paper: {PAPER_LABEL[mod]}", *(f(p.get(k)) for k in d)])
    first = next(iter(models.values()))["map_by_distance"]
    tables["distance"] = _table(["model", *(f"mAP {bucket_label(k)}" for k in first)], rows)
    if "fusion" in by_mod:
        m, paper = models[by_mod["fusion"]], PAPER["per_layer_nds"]["fusion"]
        ours = [r["NDS"] for r in m["per_layer"]]
        n = max(len(ours), len(paper))
        pad = lambda v: [f(x) for x in v] + ["-"] * (n - len(v))  # noqa: E731
        tables["layers"] = _table(
            ["NDS", *(f"layer {i}" for i in range(n))],
            [[f"{by_mod['fusion']} (this package)", *pad(ours)],
             [f"paper: {PAPER['modality']['fusion']['method']}", *pad(paper)]],
        )  # fmt: skip
        rows = [
            [
                f"{by_mod['fusion']} (this package)",
                r["num_queries"],
                f(r["mAP"]),
                "one model, first N queries kept at inference",
            ]
            for r in m["queries"]
        ]
        rows += [[f"paper: {PAPER['modality']['fusion']['method']}", q, f(v),
                  "one model retrained per query count"]
                 for q, v in PAPER["queries_map"]["fusion"].items()]  # fmt: skip
        tables["queries"] = _table(["model", "queries", "mAP", "experiment"], rows)
    return tables


def to_json(results: dict) -> str:
    """JSON text of an `analyse` result; NaN (a bucket without GT) becomes null."""

    def clean(x):
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, float) and not math.isfinite(x):
            return None
        return x

    return json.dumps(clean(results), indent=1, allow_nan=False)


# ---------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from msf3d_minimal.cli import add_dataset_options, add_runtime_options

    p = argparse.ArgumentParser(
        prog="msf3d miniature",
        description="The paper's analysis tables (modality, AP per class, mAP by distance and "
        "size, per decoder layer, fewer queries at inference) for a set of checkpoints.",
    )
    p.add_argument(
        "--checkpoint",
        action="append",
        required=True,
        metavar="NAME=PATH",
        help="a model to analyse, e.g. fusion=data_samples/checkpoints/tiny_fusion.pt "
        "(repeatable; NAME labels its column)",
    )
    add_dataset_options(p)
    p.add_argument("--out", required=True, help="results JSON to write")
    p.add_argument(
        "--queries",
        type=int,
        nargs="+",
        default=list(QUERIES),
        help=f"query counts kept at inference (default: {' '.join(map(str, QUERIES))}; each "
        "at most the model's queries)",
    )
    add_runtime_options(p, devices=("cpu", "cuda"), default_device="cpu")
    add_debug_option(p)
    return p


def _main(args) -> int:
    from msf3d_minimal.cli import check_output_file, named_checkpoints
    from msf3d_minimal.utils import atomic_write_text

    checkpoints = named_checkpoints(args.checkpoint, names_required=True)
    out = check_output_file(args.out)

    def log(*a):
        if not args.quiet:
            print(*a, file=sys.stderr)

    results = analyse(
        checkpoints, args.dataroot, args.version, args.split, args.queries, log, args.device
    )
    atomic_write_text(out, to_json(results))
    print(format_markdown(results))
    print(f"\nwrote {out}")
    return 0


main = command_main("msf3d miniature", build_parser, _main)
