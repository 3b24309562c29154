"""Reading submissions and ground truth into `BoxSet`s; the package's JSON I/O.

Both a submission (`{"meta", "results"}`) and a GT.json (`{"meta", "results", "samples"}`,
docs/design.md, "5. Public API", Metric) become a `BoxSet` (`msf3d_minimal.eval.boxes`): one
row per box, sample by sample, each sample's boxes in list order; for a submission the samples
come in the file's order (official split) or the split's order (custom split), and ``sample``
indexes the GT's token list. That order is the official tool's order (it decides score ties),
so it is kept exactly.

A file is read in up to three tries, each only when the one before fails: (1) decoded against
the file's types (`schema`: one C struct per box, fields already of the right types), the
numbers then copied column by column; (2) parsed as plain JSON, every box at once (C-level
passes over the dicts, numpy for the numbers and checks); (3) the boxes checked one by one, to
name the first bad box (the checks and where they are stricter than the devkit's:
`msf3d_minimal.eval.validate`). A large submission file (`TWO_CORES_FROM_BYTES`) is read by (1)
on two CPU cores: its samples' lists are first split off undecoded, then each half is decoded
by its own process (one forked), a few samples at a time (`_read_in_chunks`); a 72 MB file
takes 0.19 s instead of 0.26 s, the whole CLI run 0.38 s instead of 0.48 s (2 cores). Any
problem sends the file to the one-process reading, so errors are the same on both.
"""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import numpy as np

from msf3d_minimal.constants import MAX_BOXES_PER_SAMPLE
from msf3d_minimal.errors import InputValueError
from msf3d_minimal.eval import schema
from msf3d_minimal.eval.boxes import BoxSet, GroundTruth
from msf3d_minimal.eval.validate import boxes_from_results, racks_from_samples
from msf3d_minimal.utils import map_forked, no_gc, read_json

TWO_CORES_FROM_BYTES = 8 << 20  # (a fresh process reads 11 MB in 35 ms on two, 41 on one core)
CHUNK_SAMPLES = 16  # samples decoded at a time by `_read_in_chunks`


# ----------------------------------------------------------------------------- JSON files
def _plain(x):
    """json.dumps' fallback for numpy scalars and arrays."""
    if isinstance(x, (np.generic, np.ndarray)):
        return x.tolist()
    raise TypeError(f"{type(x).__name__} is not JSON serializable")


def dumps(obj) -> str:
    """JSON text as the devkit writes it: indent 2, NaN as a bare NaN.

    orjson writes it when the text it gives holds no ``null``: orjson writes NaN, inf and None
    alike as null, so only then is its text the same JSON as Python's json writes (with indent,
    Python's json runs its pure-Python encoder: ~10x slower on metrics_details' 32k numbers).
    Floats may be spelled differently (1e-05 vs 0.00001), never with another value.
    """
    import orjson

    try:
        text = orjson.dumps(obj, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)
        if b"null" not in text:
            return text.decode()
    except TypeError:  # e.g. keys that are not strings
        pass
    return json.dumps(obj, indent=2, default=_plain)


# ----------------------------------------------------------------------------- files
def _need(d, keys, where):
    if not isinstance(d, dict):
        raise InputValueError(f"{where}: expected a JSON object at the top level")
    for k in keys:
        if k not in d:
            raise InputValueError(f"{where}: missing top-level key '{k}'")


def load_gt(gt: dict | str | Path) -> GroundTruth:
    """Validate a GT.json (path or loaded dict) into a GroundTruth.

    Every sample of ``results`` needs an entry in ``samples`` with ``ego_translation`` [3] and
    ``bike_racks`` (list of {translation, size, rotation}). A file is read as `load_submission`
    reads one (typed first).
    """
    with no_gc():
        if isinstance(gt, (str, Path)):
            return _typed_first(gt, schema.GTFile, _load_gt)
        return _load_gt(gt, "GT")


def _typed_first(path, kind: type, load):
    """``load(data, where, typed)`` on the file decoded against ``kind`` (`schema`), and when
    that gives None (the types do not describe the file, or a value is bad) on its plain JSON
    parse, whose checks name the problem. Call with the collector off."""
    typed = schema.decode(path, kind)
    out = None if typed is None else load(typed, str(path), typed=True)
    del typed  # freed while the collector is off: at its next run it would scan it all
    return out if out is not None else load(read_json(path), str(path))


def _load_gt(data, where: str, typed: bool = False) -> GroundTruth | None:
    _need(data, ("meta", "results", "samples"), where)
    results, samples = data["results"], data["samples"]
    for key in ("results", "samples"):
        if not isinstance(data[key], dict):
            raise InputValueError(f"{where}: '{key}' must be an object keyed by sample token")
    tokens = list(results)
    if not tokens:
        raise InputValueError(f"{where}: the ground truth has no samples")
    missing = [t for t in tokens if not isinstance(samples.get(t), dict)]
    if missing:
        raise InputValueError(
            f"{where}: samples section misses token {missing[0]} (and {len(missing) - 1} more)"
        )
    boxes = boxes_from_results(results, tokens, where, is_gt=True, typed=typed)
    if boxes is None:  # (typed only)
        return None
    try:
        ego = np.asarray([samples[t]["ego_translation"] for t in tokens], dtype=np.float64)
    except KeyError as e:
        raise InputValueError(f"{where}: a samples entry misses {e}") from None
    if ego.shape != (len(tokens), 3) or not np.isfinite(ego).all():
        raise InputValueError(f"{where}: ego_translation must be 3 finite numbers per sample")
    meta = data["meta"] if isinstance(data["meta"], dict) else {}
    return GroundTruth(boxes, ego, racks_from_samples(samples, tokens, where), meta)


def _sample_tokens(res: dict, gt: GroundTruth, where: str) -> list:
    """The submission's samples to evaluate, in the official tool's order (see load_submission)."""
    for tok, lst in res.items():
        if isinstance(lst, list) and len(lst) > MAX_BOXES_PER_SAMPLE:
            raise InputValueError(
                f"{where}: sample {tok} has {len(lst)} boxes; at most {MAX_BOXES_PER_SAMPLE} "
                "boxes per sample are allowed"
            )
    if gt.meta.get("custom_split", False):
        missing = [t for t in gt.tokens if t not in res]
        if missing:
            raise InputValueError(
                f"{where}: {len(missing)} sample(s) of the split are missing, e.g. {missing[0]}"
            )
        return list(gt.tokens)
    gt_tokens = set(gt.tokens)
    if set(res) != gt_tokens:
        extra = [t for t in res if t not in gt_tokens]
        missing = [t for t in gt.tokens if t not in res]
        raise InputValueError(
            f"{where}: the sample set differs from the ground truth: {len(missing)} missing "
            f"(e.g. {missing[:1]}), {len(extra)} not in the GT (e.g. {extra[:1]})"
        )
    return list(res)


def load_submission(results: dict | str | Path, gt: GroundTruth) -> tuple[BoxSet, dict]:
    """Validate a submission (path or loaded dict) against the GT's sample set.

    Returns (boxes, meta). Official split (``gt.meta['custom_split']`` false or absent): the
    submission's sample set must equal the GT's, boxes are kept in the file's sample order.
    Custom split: samples are taken in the GT's order, extra tokens ignored, a missing one is an
    error (as the devkit's load_prediction_of_sample_tokens).

    A file is first decoded against its types (`schema`), on two CPU cores when it is large
    (`TWO_CORES_FROM_BYTES`; the second half of its samples in a forked child process,
    `utils.map_forked`); one they do not describe, or with a bad value, is read again as plain
    JSON, whose checks name the problem.
    """
    with no_gc():  # also while the parsed file is freed: the collector would scan all of it
        if not isinstance(results, (str, Path)):
            return _load_submission(gt, results, "submission")
        large = Path(results).is_file() and Path(results).stat().st_size >= TWO_CORES_FROM_BYTES
        out = _read_on_two_cores(results, gt) if large else None
        return out or _typed_first(results, schema.Submission, partial(_load_submission, gt))


def _read_on_two_cores(path, gt: GroundTruth):
    """`load_submission` of a large file, its samples decoded in two processes at once (None:
    the file is not exactly of the types, to be read again as `_typed_first` does)."""
    lazy = schema.lazy_submission(path)
    if lazy is None:
        return None
    try:
        return _load_submission(gt, lazy, str(path), read_boxes=_boxes_from_texts)
    except (InputValueError, ChildProcessError):  # (the one-process reading says what is wrong,
        return None  # or the problem it checks first)


def _boxes_from_texts(texts: dict, tokens: list, where: str) -> BoxSet | None:
    """`boxes_from_results` on ``{token: undecoded list}`` (`schema.lazy_submission`): the
    samples cut in two halves of equal text, one read here, the other by a forked process.
    None where the file has samples it does not evaluate (custom split: their box count, which
    the limit applies to, is unknown undecoded)."""
    if len(texts) != len(tokens):
        return None
    ends = np.cumsum([len(texts[t]) for t in tokens])
    cut = int(np.searchsorted(ends, ends[-1] / 2)) + 1 if tokens else 0
    halves = map_forked(partial(_read_in_chunks, texts, where=where), [tokens[:cut], tokens[cut:]])
    return None if any(h is None for h in halves) else BoxSet.concat(halves)


def _read_in_chunks(texts: dict, tokens: list, where: str) -> BoxSet | None:
    """The boxes of ``tokens``, decoded `CHUNK_SAMPLES` samples at a time: each chunk's Python
    objects are freed before the next is decoded, so the memory is reused (fresh memory must be
    faulted in page by page, a third of the decode time of a whole 72 MB file on a VM)."""
    parts = []
    for i in range(0, max(len(tokens), 1), CHUNK_SAMPLES):
        chunk = tokens[i : i + CHUNK_SAMPLES]
        lists = schema.decode_predictions(texts, chunk)
        if lists is None or max(map(len, lists.values()), default=0) > MAX_BOXES_PER_SAMPLE:
            return None
        boxes = boxes_from_results(lists, chunk, where, typed=True)
        if boxes is None:
            return None
        parts.append(boxes)
    return BoxSet.concat(parts)


def _load_submission(gt: GroundTruth, data, where: str, typed: bool = False, read_boxes=None):
    _need(data, ("results", "meta"), where)
    res = data["results"]
    if not isinstance(data["meta"], dict):  # (meta: null used to surface as a TypeError)
        raise InputValueError(f"{where}: 'meta' must be an object, got {data['meta']!r}")
    if not isinstance(res, dict):
        raise InputValueError(f"{where}: 'results' must be an object {{sample_token: [boxes]}}")
    tokens = _sample_tokens(res, gt, where)
    if read_boxes is None:
        boxes = boxes_from_results(res, tokens, where, typed=typed)
    else:  # (undecoded lists: `_read_on_two_cores`)
        boxes = read_boxes(res, tokens, where)
    if boxes is None:  # (typed only)
        return None
    # rows stay in the submission's order; sample indices point into the GT's token list
    gt_index = {t: i for i, t in enumerate(gt.tokens)}
    remap = np.array([gt_index[t] for t in tokens], dtype=np.int64)
    boxes.sample = remap[boxes.sample] if len(boxes) else boxes.sample
    boxes.tokens = list(gt.tokens)
    return boxes, data["meta"]
