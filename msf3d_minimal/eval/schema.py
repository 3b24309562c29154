"""The metric's two input files as types, for a typed JSON decode (msgspec) of large files.

A submission ``{"meta", "results": {sample_token: [box, ...]}}`` or a GT.json (the same plus
``samples``) decoded against these types comes out as one small C struct per box, every field
already of the right JSON type and array length: about 2x faster than a generic parse into
dicts (no dict per box, no hashing of its keys); `msf3d_minimal.eval.validate` then copies the
numbers column by column.

This is a fast path only. A file these types do not describe exactly (a missing field, a
string where a number belongs, an unknown class name, a float ``num_pts``, Infinity, nesting
too deep, ...) decodes to None and is read by the generic parser, whose checks name the bad
box. Fields the types do not list are ignored, as the generic reader ignores them. A null
velocity component is NaN, as in the generic reader.
"""

from __future__ import annotations

import mmap
from pathlib import Path
from typing import Any, Literal

import msgspec

from msf3d_minimal.constants import ATTRIBUTES, CLASSES

ClassName = Literal[tuple(CLASSES)]  # (decoded as these very str objects: fast dict look-ups)
AttributeName = Literal[tuple(["", *ATTRIBUTES])]
NUM_PTS_UNSET = -1  # a prediction without num_pts (the devkit's default)
Speed = float | None  # vx or vy: null (or NaN) when unknown


class _Box(msgspec.Struct, gc=False):  # gc=False: no cycles, nothing for the collector to scan
    sample_token: str
    translation: tuple[float, float, float]  # center x, y, z (m)
    size: tuple[float, float, float]  # w, l, h (m)
    rotation: tuple[float, float, float, float]  # quaternion w, x, y, z
    velocity: tuple[Speed, Speed]  # vx, vy (m/s)
    detection_name: ClassName
    attribute_name: AttributeName


class Prediction(_Box, gc=False):
    detection_score: float
    num_pts: int = NUM_PTS_UNSET


class GTBox(_Box, gc=False):
    num_pts: int  # LiDAR + radar points inside the box


class Submission(msgspec.Struct):
    meta: Any
    results: dict[str, list[Prediction]]


class GTFile(msgspec.Struct):
    meta: Any
    results: dict[str, list[GTBox]]
    samples: dict[str, Any]  # token -> {ego_translation, bike_racks}: small, kept as JSON


class LazySubmission(msgspec.Struct):
    """A submission with each sample's list of boxes left as its JSON text (decode_predictions)."""

    meta: Any
    results: dict[str, msgspec.Raw]


_DECODERS = {
    kind: msgspec.json.Decoder(kind)
    for kind in (Submission, GTFile, LazySubmission, list[Prediction])
}


def _mapped(path: str | Path) -> mmap.mmap | None:
    """The file at ``path`` mapped read-only into memory (unmapped when the last reference to it,
    or to a `msgspec.Raw` text in it, is freed); None when it cannot be read or is empty."""
    try:
        with open(path, "rb") as f:
            return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError):  # (an empty file: ValueError)
        return None


def decode(path: str | Path, kind: type) -> dict | None:
    """The file at ``path`` as a dict of its top-level fields, each box a `Prediction`
    (``kind`` `Submission`) or `GTBox` (`GTFile`); None when the file is not exactly of
    these types (or not JSON, or unreadable)."""
    text = _mapped(path)
    try:
        try:
            data = None if text is None else _DECODERS[kind].decode(text)
        except msgspec.DecodeError:
            data = _decode_bare_nan(text[:], kind) if text.find(b"NaN") >= 0 else None
    except (RecursionError, msgspec.DecodeError):
        return None
    return None if data is None else {f: getattr(data, f) for f in kind.__struct_fields__}


def lazy_submission(path: str | Path) -> dict | None:
    """The submission at ``path`` as a dict of its top-level fields, each ``results[token]`` the
    undecoded text of that sample's list (read by `decode_predictions`; the texts point into the
    mapped file); None when the file is not a JSON object of that shape or not strict JSON (e.g.
    bare NaN)."""
    text = _mapped(path)
    try:
        data = None if text is None else _DECODERS[LazySubmission].decode(text)
    except (RecursionError, msgspec.DecodeError):
        return None
    return None if data is None else {"meta": data.meta, "results": data.results}


def decode_predictions(texts: dict, tokens: list) -> dict | None:
    """``{token: [Prediction]}`` for the undecoded lists ``texts[token]`` (`lazy_submission`);
    None if one is not a list of predictions of the types."""
    decode = _DECODERS[list[Prediction]].decode
    try:
        return {t: decode(texts[t]) for t in tokens}
    except (msgspec.DecodeError, RecursionError):
        return None


def _decode_bare_nan(text: bytes, kind: type):
    """Decode a file with bare NaN (as Python's json writes NaN velocities) as if each were
    null; None unless every replaced NaN was a velocity component (not text in a string)."""
    if b"null" in text:  # (then a null could not be told from a replaced NaN)
        return None
    data = _DECODERS[kind].decode(text.replace(b"NaN", b"null"))
    nulls = sum(v is None for lst in data.results.values() for b in lst for v in b.velocity)
    return data if nulls == text.count(b"NaN") else None
