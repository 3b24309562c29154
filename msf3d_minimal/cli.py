"""Command-line options that several commands share, in one place.

``python -m msf3d_minimal COMMAND`` dispatches to the module that owns each command
(`msf3d_minimal.__main__`); the commands that run a model (demo, predict, train, miniature,
robustness) take the same runtime options from here, and the commands that write one file
check it here before their long work starts. Error reporting (``--debug``, exit codes) lives in
`msf3d_minimal.errors`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from msf3d_minimal.errors import InputValueError, NotWritableError
from msf3d_minimal.utils import check_writable_dir


def add_runtime_options(p: argparse.ArgumentParser, devices=(), default_device=None) -> None:
    """``--device`` (one of ``devices``; left out when there are none), ``--threads`` and
    ``--quiet``. Apply them with `apply_runtime_options`."""
    if devices:
        p.add_argument("--device", default=default_device, choices=list(devices))
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_dataset_options(
    p: argparse.ArgumentParser,
    dataroot=None,
    version="v1.0-synthetic",
    split="val",
    split_role: str = "split",
) -> None:
    """``--dataroot`` (required when ``dataroot`` is None), ``--version`` (None: the one
    ``v1.0-*`` table folder) and ``--split`` (None: every sample; ``split_role`` says what it
    is for): the dataset a command reads."""
    shown = "(default: %(default)s)"
    p.add_argument("--dataroot", default=dataroot, required=dataroot is None,
                   help="nuScenes-format dataset folder" + ("" if dataroot is None else " " + shown))  # fmt: skip
    p.add_argument("--version", default=version, help="table folder, e.g. v1.0-mini "
                   + ("(default: the one v1.0-* folder)" if version is None else shown))  # fmt: skip
    p.add_argument("--split", default=split, help=f"{split_role}: official or splits.json name "
                   + ("(default: every sample)" if split is None else shown))  # fmt: skip


def apply_runtime_options(args: argparse.Namespace) -> None:
    """Set ``--threads``; refuse ``--threads`` below 1 and ``--device cuda`` on a machine
    without CUDA (InputValueError)."""
    import torch  # (the metric's commands never come here and import without torch)

    if args.threads is not None and args.threads < 1:
        raise InputValueError(f"--threads must be >= 1, got {args.threads}")
    if args.threads:
        torch.set_num_threads(args.threads)
    if getattr(args, "device", None) == "cuda" and not torch.cuda.is_available():
        raise InputValueError("--device cuda was asked for but torch.cuda.is_available() is False")


def apply_overrides(cfg, assignments):
    """``--set section.field=value`` strings applied with `Config.set` (each value converted
    to its field's type and range-checked there; InputValueError / InputKeyError naming it)."""
    for a in assignments or ():
        if "=" not in a:
            raise InputValueError(f"--set expects section.field=value, got {a!r}")
        key, value = a.split("=", 1)
        cfg.set(key.strip(), value.strip())
    return cfg


def check_output_file(path, what: str = "--out") -> Path:
    """Check before predicting that the file ``path`` can be written: its folder is writable
    and it is not itself a folder (NotWritableError naming ``what``)."""
    path = Path(path)
    if path.is_dir():
        raise NotWritableError(f"{what} {path} is a folder; give the file to write")
    if path.parent.exists() and not path.parent.is_dir():
        raise NotWritableError(f"{what} {path}: {path.parent} is a file, not a folder")
    check_writable_dir(path.parent, what=f"{what} {path}: folder")
    return path


def named_checkpoints(texts, names_required: bool = False) -> dict[str, str]:
    """``--checkpoint`` values, ``NAME=PATH`` or ``PATH`` (named by its file stem) -> {name:
    path} in the order given. InputValueError naming the argument for an empty name or path, a
    bare PATH when ``names_required``, or a name given twice."""
    checkpoints: dict[str, str] = {}
    for text in texts:
        name, sep, path = str(text).partition("=")
        if not sep and not names_required:
            name, path = Path(text).stem, text
        elif not sep or not name.strip() or not path.strip():
            form = "NAME=PATH" if names_required else "PATH or NAME=PATH"
            raise InputValueError(
                f"--checkpoint {text!r} must be {form}, e.g. fusion=data_samples/checkpoints/"
                "tiny_fusion.pt"
            )
        name, path = name.strip(), path.strip()
        if name in checkpoints:
            raise InputValueError(f"--checkpoint name {name!r} is given twice (use NAME=PATH)")
        checkpoints[name] = path
    return checkpoints
