"""Boxes as the metric's files give them (JSON dicts, or `schema` structs) -> checked `BoxSet`
columns, or an error naming the first bad box.

Every list of boxes is read in one pass first (`_fast_boxes`: C-level passes over the items,
numpy for the numbers and checks), which gives None (or raises) on any problem; only then are
the boxes checked one by one (`_check_fields`), to name the first bad box (`_read`).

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

import operator
from itertools import chain, repeat

import numpy as np

from msf3d_minimal.constants import ATTRIBUTES, CLASS_INDEX, CLASSES
from msf3d_minimal.errors import InputValueError
from msf3d_minimal.eval.boxes import BoxSet
from msf3d_minimal.utils import no_gc

GEOMETRY = {"translation": 3, "size": 3, "rotation": 4, "velocity": 2}  # field -> width
FINITE = ("translation", "size", "rotation")  # velocity may be NaN
ATTR_INDEX = {"": -1, **{name: i for i, name in enumerate(ATTRIBUTES)}}  # '' -> -1
NAMES = {"detection_name": CLASS_INDEX, "attribute_name": ATTR_INDEX}  # field -> code of a name
ALLOWED = {"detection_name": list(CLASSES), "attribute_name": ["", *ATTRIBUTES]}
NOT_NUMBERS = (str, bool, np.bool_)  # numpy would read "1.5" and True as numbers


def _only(values: list, integers: bool = False) -> bool:
    """Whether ``values`` hold numbers only (None, read as NaN, counts as one unless
    ``integers``): no str or bool, and with ``integers`` no float either."""
    kinds = set(map(type, values))
    if integers:
        return all(issubclass(t, (int, np.integer)) and not issubclass(t, NOT_NUMBERS) for t in kinds)  # fmt: skip
    return not any(issubclass(t, NOT_NUMBERS) for t in kinds)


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


def racks_from_samples(samples: dict, tokens: list, where: str) -> BoxSet:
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
