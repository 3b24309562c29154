"""Predict: a checkpoint -> a nuScenes submission JSON for every sample of a split.

``python -m msf3d_minimal predict --checkpoint CKPT --dataroot D --version V [--split S]
--out results.json [--all-layers]``. The checkpoint holds its config
(`msf3d_minimal.checkpoint.save_checkpoint`), so no model options are needed. Steps:

1. rebuild the model from the checkpoint's config and load its weights (``weights_only``);
2. read the split with `NuScenesDataset` (its GT plays no part in predicting);
3. one forward pass per batch; NMS-free top-K decoding of the last decoder layer
   (`BoxCoder.decode_topk`, as `model.predict` does) and, with ``--all-layers``, of every layer
   from the same pass (for the per-layer breakdown of the paper);
4. LIDAR_TOP boxes -> global nuScenes boxes and the submission dict with
   `msf3d_minimal.eval.export` (the one place where that conversion lives), written atomically.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from msf3d_minimal.cli import add_dataset_options, add_runtime_options, check_output_file
from msf3d_minimal.constants import MODALITY_BRANCHES
from msf3d_minimal.errors import add_debug_option, command_main
from msf3d_minimal.eval.export import write_submission
from msf3d_minimal.utils import numpy_blas_on_one_thread, progress


def decode_layers(model, outputs: dict, batch: dict, layers, topk: int | None = None) -> dict:
    """Detections of several decoder layers from one forward pass.

    Args:
        model: the detector (its ``box_coder`` decodes, its ``cfg.head.topk`` is the default K).
        outputs: ``model(batch)`` with ``cls_logits`` / ``box_code`` [L, B, Q, 10].
        layers: decoder layer indices (negative counts from the last).
    Returns:
        {layer: [per-sample dict(boxes [N, 9], scores [N], labels [N], sample_token)]} with the
        same content as ``model.predict(batch, layer=layer)``.
    """
    topk = model.cfg.head.topk if topk is None else topk
    num_layers = outputs["cls_logits"].shape[0]
    result = {}
    for layer in layers:
        if not -num_layers <= layer < num_layers:
            raise IndexError(f"layer {layer} out of range for {num_layers} decoder layers")
        cls_logits, box_code = (
            outputs["cls_logits"][layer],
            outputs["box_code"][layer],
        )  # (B, Q, 10)
        dets = []
        for i in range(cls_logits.shape[0]):
            det = model.box_coder.decode_topk(cls_logits[i], box_code[i], topk)
            det["sample_token"] = batch["sample_token"][i]
            dets.append(det)
        result[layer % num_layers] = dets
    return result


@torch.no_grad()
def predict_dataset(
    model, dataset, layers=(-1,), batch_size: int = 1, log=print, quiet: bool = True
) -> dict:
    """Run ``model`` (eval mode) over every sample of ``dataset`` (``quiet=False``: a progress
    bar when stderr is a terminal).

    Returns {layer: {sample_token: detection dict (LIDAR_TOP boxes) + ``lidar2ego`` and
    ``ego2global`` [4, 4] of that sample}}, samples in dataset order."""
    from msf3d_minimal.distributed import to_device

    model.eval()
    device = next(model.parameters()).device
    out: dict = {}
    t0 = time.perf_counter()
    batches = progress(ordered_loader(dataset, batch_size), desc="predict", quiet=quiet)
    with numpy_blas_on_one_thread():  # (the same numbers, faster: see its docstring)
        for batch in batches:
            batch = to_device(batch, device)
            per_layer = decode_layers(model, model(batch), batch, layers)
            for layer, dets in per_layer.items():
                for i, det in enumerate(dets):
                    out.setdefault(layer, {})[det["sample_token"]] = with_poses(det, batch, i)
    n = len(dataset)
    log(f"predicted {n} samples in {time.perf_counter() - t0:.1f} s")
    return out


def ordered_loader(dataset, batch_size: int = 1) -> DataLoader:
    """The samples of ``dataset`` in order, collated. Its own generator: a DataLoader iterator
    draws a seed, which must not move the global RNG (training predicts between epochs;
    dropout would see other random numbers)."""
    from msf3d_minimal.data import collate

    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=False,
        collate_fn=collate,
        generator=torch.Generator(),
    )


def with_poses(det: dict, batch: dict, i: int) -> dict:
    """Detection ``det`` of sample ``i`` of ``batch`` on the CPU, with that sample's
    ``lidar2ego`` and ``ego2global`` [4, 4] (what `to_submission` needs)."""
    det = {k: v.cpu() if torch.is_tensor(v) else v for k, v in det.items()}
    det["lidar2ego"] = batch["lidar2ego"][i].cpu()
    det["ego2global"] = batch["ego2global"][i].cpu()
    return det


def to_submission(detections: dict, cfg) -> dict:
    """{sample_token: detection dict} (LIDAR_TOP boxes + lidar2ego, ego2global) -> nuScenes
    submission dict (global frame), by `msf3d_minimal.eval.export.build_submission`."""
    from msf3d_minimal.eval.export import build_submission

    return build_submission(list(detections.values()), cfg.modality)


def predict_split(
    model, cfg, dataroot, version: str, split: str | None, layers=(-1,), log=print, quiet=True
) -> dict:
    """{layer: submission dict} for every sample of ``split``."""
    from msf3d_minimal.data import NuScenesDataset

    load_images = MODALITY_BRANCHES[cfg.modality][0]  # (a LiDAR-only model needs no JPEGs)
    dataset = NuScenesDataset.from_config(cfg, dataroot, version, split, load_images=load_images)
    dataset.check_sensor_files()  # a missing file is named before the first forward pass
    per_layer = predict_dataset(model, dataset, layers, log=log, quiet=quiet)
    return {layer: to_submission(dets, cfg) for layer, dets in per_layer.items()}


def evaluate_model(
    model, cfg, dataroot, version: str, split: str, out_dir, log=print, layers=(-1,)
) -> dict:
    """Predict ``split``, write ``results.json`` (last layer) under ``out_dir`` and score it with
    `msf3d_minimal.eval.evaluate`; returns the metrics summary of the last layer (with
    ``per_layer`` {layer: summary} when several layers are asked for)."""
    from msf3d_minimal.eval import evaluate
    from msf3d_minimal.eval.gt import gt_from_tables

    out_dir = Path(out_dir)
    subs = predict_split(model, cfg, dataroot, version, split, layers, log)
    gt = gt_from_tables(dataroot, version, split)
    last = max(subs)
    write_submission(out_dir / "results.json", subs[last])
    summary = evaluate(gt, subs[last])
    if len(subs) > 1:
        summary = dict(summary, per_layer={layer: evaluate(gt, s) for layer, s in subs.items()})
    return summary


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="msf3d predict",
        description="Write a nuScenes submission JSON for every sample of a split "
        "(the checkpoint holds its config).",
    )
    p.add_argument("--checkpoint", required=True, help="checkpoint written by train (or final.pt)")
    add_dataset_options(p, split=None)
    p.add_argument("--out", required=True, help="submission JSON to write")
    p.add_argument(
        "--all-layers",
        action="store_true",
        help="also write results_layer{l}.json for every decoder layer (one pass)",
    )
    add_runtime_options(p, devices=("cpu", "cuda"), default_device="cpu")
    add_debug_option(p)
    return p


def _main(args) -> int:
    from msf3d_minimal.checkpoint import model_from_checkpoint

    check_output_file(args.out)
    model, cfg = model_from_checkpoint(args.checkpoint, map_location=args.device)
    layers = range(cfg.head.num_layers) if args.all_layers else (-1,)
    subs = predict_split(
        model, cfg, args.dataroot, args.version, args.split, layers, quiet=args.quiet
    )
    out = Path(args.out)
    last = max(subs)
    write_submission(out, subs[last])
    n = len(subs[last]["results"])
    boxes = sum(len(v) for v in subs[last]["results"].values())
    print(f"wrote {out}: {n} samples, {boxes} boxes ({cfg.name}/{cfg.modality}, layer {last})")
    if args.all_layers:
        for layer, sub in subs.items():
            path = out.with_name(f"{out.stem}_layer{layer}{out.suffix}")
            write_submission(path, sub)
        print(f"wrote {len(subs)} per-layer files {out.stem}_layer*.json beside it")
    return 0


main = command_main("msf3d predict", build_parser, _main)
