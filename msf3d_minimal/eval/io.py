"""Reading and validating submissions and ground truth into `BoxSet`s; the package's JSON I/O.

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
name the first bad box (`_read`). A large submission file (`TWO_CORES_FROM_BYTES`) is read by
(1) on two CPU cores: its samples' lists are first split off undecoded, then each half is
decoded by its own process (one forked), a few samples at a time (`_read_in_chunks`); a 72 MB
file takes 0.19 s instead of 0.26 s, the whole CLI run 0.38 s instead of 0.48 s (2 cores). Any
problem sends the file to the one-process reading, so errors are the same on both.

Departures from the official loader (nuscenes-devkit 1.2.0), all stricter, never different
numbers on valid input: a missing ``detection_score`` is an error (the devkit defaults the
score to -1); translation, size, rotation and score must be finite (the devkit
only rejects NaN) and sizes > 0 (the devkit asserts this only for matched pairs); a box's
``sample_token`` must equal the key it is listed under; the 500-box limit is checked on every
sample of the file; numbers must be JSON numbers (a string "1.5" or ``true`` is an error, and
``num_pts`` an integer: the devkit truncates 5.7 to 5). Velocity may be NaN (the database has
NaN velocities too); a JSON null number is read as NaN, so it passes only in a velocity.
"""

from __future__ import annotations

import json
import operator
from functools import partial
from itertools import chain, repeat
from pathlib import Path

import numpy as np

from msf3d_minimal.constants import ATTRIBUTES, CLASS_INDEX, CLASSES, MAX_BOXES_PER_SAMPLE
from msf3d_minimal.errors import InputValueError
from msf3d_minimal.eval import schema
from msf3d_minimal.eval.boxes import BoxSet, GroundTruth
from msf3d_minimal.utils import map_forked, no_gc, read_json

GEOMETRY = {"translation": 3, "size": 3, "rotation": 4, "velocity": 2}  # field -> width
FINITE = ("translation", "size", "rotation")  # velocity may be NaN
ATTR_INDEX = {"": -1, **{name: i for i, name in enumerate(ATTRIBUTES)}}  # '' -> -1
NAMES = {"detection_name": CLASS_INDEX, "attribute_name": ATTR_INDEX}  # field -> code of a name
ALLOWED = {"detection_name": list(CLASSES), "attribute_name": ["", *ATTRIBUTES]}
NOT_NUMBERS = (str, bool, np.bool_)  # numpy would read "1.5" and True as numbers
TWO_CORES_FROM_BYTES = 8 << 20  # (a fresh process reads 11 MB in 35 ms on two, 41 on one core)
CHUNK_SAMPLES = 16  # samples decoded at a time by `_read_in_chunks`


def _only(values: list, integers: bool = False) -> bool:
    """Whether ``values`` hold numbers only (None, read as NaN, counts as one unless
    ``integers``): no str or bool, and with ``integers`` no float either."""
    kinds = set(map(type, values))
    if integers:
        return all(issubclass(t, (int, np.integer)) and not issubclass(t, NOT_NUMBERS) for t in kinds)  # fmt: skip
    return not any(issubclass(t, NOT_NUMBERS) for t in kinds)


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


# ----------------------------------------------------------------------------- boxes
def _read(fast, items: list, check_item, where: str):
    """``fast()``: every item at once, returning None (or raising) on any problem; only then
    ``check_item(i, item)`` on each item in turn, which raises naming the first bad one
    (``check_item`` None: return None)."""
    try:
        out = fast()
    except (KeyError, TypeError, ValueError, IndexError, OverflowError):
        out = None
    if out is not None or check_item is None:
        return out
    for i, item in enumerate(items):
        check_item(i, item)
    raise InputValueError(f"{where}: the boxes could not be read")  # (every box passed alone)


def _stack(items: list, get, widths: dict, typed: bool = False) -> list | None:
    """float64 [n, width] arrays of the fields ``widths`` (name -> width) of ``items``, read by
    ``get(name, ...)``; None if a list's length differs (typed: the decoder has checked them)."""
    n, total = len(items), sum(widths.values())
    lists = chain.from_iterable(map(get(*widths), items))  # every field of item 0, of item 1, ...
    if typed:
        flat = np.fromiter(chain.from_iterable(lists), np.float64, count=n * total)
    else:
        if n and any(set(map(len, map(get(k), items))) != {w} for k, w in widths.items()):
            return None
        values = list(chain.from_iterable(lists))
        if not _only(values):
            return None
        flat = np.array(values, dtype=np.float64)
    parts = np.split(flat.reshape(n, total), np.cumsum([*widths.values()])[:-1], 1)
    return [np.ascontiguousarray(a) for a in parts]


def _check_fields(at: str, b, keys) -> None:
    """Raise naming the first problem of one box (or rack) ``b`` in ``keys``."""
    if not isinstance(b, dict):
        raise InputValueError(f"{at} is not an object")
    for key in keys:
        if key not in b:
            raise InputValueError(f"{at} misses '{key}'")
    for key in keys:
        v, width = b[key], GEOMETRY.get(key, 0)
        if width and not (isinstance(v, list) and len(v) == width):
            raise InputValueError(f"{at} field '{key}' must have {width} values, got {v!r}")
        if key in NAMES:
            if not isinstance(v, str) or v not in NAMES[key]:
                raise InputValueError(f"{at} has unknown {key} {v!r}; expected one of {ALLOWED[key]}")  # fmt: skip
            continue
        if key == "sample_token":
            continue
        if not _only(v if width else [v]):
            raise InputValueError(f"{at} field '{key}' is not numeric: {v!r}")
        # (orjson reads integers past 64 bits as floats: 10**30 in a file is 1e+30 here, so a
        # float literal that large is 'out of range' too, and the message shows orjson's value)
        if key == "num_pts" and isinstance(v, float) and v.is_integer() and abs(v) >= 2**63:
            raise InputValueError(f"{at} field 'num_pts' is out of range: {v!r}")
        if key == "num_pts" and not _only([v], integers=True):
            raise InputValueError(f"{at} field 'num_pts' must be an integer: {v!r}")
        try:
            a = np.asarray(v, dtype=np.int64 if key == "num_pts" else np.float64)
        except (TypeError, ValueError):
            raise InputValueError(f"{at} field '{key}' is not numeric: {v!r}") from None
        except OverflowError:
            raise InputValueError(f"{at} field '{key}' is out of range: {v!r}") from None
        if a.shape != ((width,) if width else ()):
            raise InputValueError(f"{at} field '{key}' must be {width or 'one'} number(s): {v!r}")
        if (key in FINITE or key == "detection_score") and not np.isfinite(a).all():
            raise InputValueError(f"{at} has a non-finite '{key}' ({v!r}); NaN/inf is not allowed there")  # fmt: skip
        if key == "size" and not (a > 0).all():
            raise InputValueError(f"{at} has size <= 0 ({v!r})")


def boxes_from_results(
    results: dict, tokens: list, where: str, is_gt: bool = False, typed: bool = False
) -> BoxSet | None:
    """Validate the boxes of ``results[token]`` for ``tokens`` (in that order) into a BoxSet.

    where: a name for error messages (the file). GT boxes need ``num_pts`` and
    ``attribute_name``; predictions need ``detection_score`` and ``attribute_name`` and may carry
    ``num_pts`` (the devkit reads it; default -1). typed: the boxes are `schema` structs
    (`Prediction` or `GTBox`, fields of the right types already); then a bad value gives None
    instead of an error, and the caller reads the file again as dicts to name the bad box.
    """
    lists = [results[t] for t in tokens]
    for tok, lst in zip(tokens, lists):
        if not isinstance(lst, list):
            raise InputValueError(f"{where}: results[{tok!r}] must be a list of boxes")
    counts = np.fromiter(map(len, lists), np.int64, count=len(lists))
    boxes = list(chain.from_iterable(lists))
    sample = np.repeat(np.arange(len(tokens), dtype=np.int64), counts)
    first = np.cumsum(counts) - counts  # row of each sample's box 0
    keys = ("sample_token", *GEOMETRY, *NAMES, "num_pts" if is_gt else "detection_score")

    def check_box(i, b):
        s = sample[i]
        at = f"{where}: box {i - first[s]} of sample {tokens[s]}"
        _check_fields(at, b, keys)
        if b["sample_token"] != tokens[s]:
            raise InputValueError(f"{at} is listed under sample {tokens[s]} but its sample_token is {b['sample_token']!r}")  # fmt: skip
        if "num_pts" in b and not is_gt:
            _check_fields(at, b, ("num_pts",))

    with no_gc():
        fast = lambda: _fast_boxes(boxes, tokens, counts, sample, keys, typed)  # noqa: E731
        return _read(fast, boxes, None if typed else check_box, where)


def _fast_boxes(boxes, tokens, counts, sample, keys, typed=False) -> BoxSet | None:
    """The fast path of `boxes_from_results` (None: some box is bad)."""
    n, is_gt = len(boxes), keys[-1] == "num_pts"
    get = operator.attrgetter if typed else operator.itemgetter
    column = lambda key: map(get(key), boxes)  # noqa: E731
    owners = chain.from_iterable(map(repeat, tokens, counts.tolist()))
    if not all(map(operator.eq, column("sample_token"), owners)):
        return None
    geometry = _stack(boxes, get, GEOMETRY, typed)
    if geometry is None or not all(np.isfinite(a).all() for a in geometry[:3]):
        return None
    translation, size, rotation, velocity = geometry
    label = np.fromiter(map(CLASS_INDEX.__getitem__, column("detection_name")), np.int64, count=n)
    attr = np.fromiter(map(ATTR_INDEX.__getitem__, column("attribute_name")), np.int64, count=n)
    last = list(column(keys[-1]))
    if not typed and not _only(last, integers=is_gt):
        return None
    values = np.array(last, dtype=np.int64 if is_gt else np.float64)
    if values.shape != (n,) or not (size > 0).all() or not np.isfinite(values).all():
        return None
    score, num_pts = (np.full(n, -1.0), values) if is_gt else (values, np.full(n, -1, np.int64))
    if typed and not is_gt:  # (a Prediction always has num_pts, -1 when the file has none)
        num_pts = np.fromiter(column("num_pts"), np.int64, count=n)
    elif not is_gt and n and max(map(len, boxes)) > len(keys):  # some predictions carry num_pts
        idx = [i for i, b in enumerate(boxes) if "num_pts" in b]
        given = [boxes[i]["num_pts"] for i in idx]
        if not _only(given, integers=True):
            return None
        num_pts[idx] = np.array(given, dtype=np.int64)
    return BoxSet(list(tokens), sample, translation, size, rotation, velocity, label, score,
                  attr, num_pts)  # fmt: skip


def _racks(samples: dict, tokens: list, where: str) -> BoxSet:
    """The bicycle racks of every sample as a BoxSet (geometry only)."""
    lists = [samples[t].get("bike_racks") for t in tokens]
    for t, racks in zip(tokens, lists):
        if not isinstance(racks, list):
            raise InputValueError(f"{where}: samples[{t!r}]['bike_racks'] must be a list")
    racks = list(chain.from_iterable(lists))
    k, widths = len(racks), {"translation": 3, "size": 3, "rotation": 4}
    fast = lambda: _stack(racks, operator.itemgetter, widths)  # noqa: E731
    check = lambda i, r: _check_fields(f"{where} bike_racks: rack {i}", r, widths)  # noqa: E731
    tr, sz, rot = _read(fast, racks, check, where)
    counts = np.fromiter(map(len, lists), np.int64, count=len(lists))
    sample = np.repeat(np.arange(len(tokens), dtype=np.int64), counts)
    zeros = np.zeros(k, np.int64)
    return BoxSet(tokens, sample, tr, sz, rot, np.zeros((k, 2)), zeros, np.zeros(k), zeros, zeros)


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
    return GroundTruth(boxes, ego, _racks(samples, tokens, where), meta)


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
