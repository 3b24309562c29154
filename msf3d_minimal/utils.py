"""Small helpers every module uses: seeding, atomic file writes and the one JSON reader."""

from __future__ import annotations

import contextlib
import gc
import json
import mmap
import os
import pickle
import random
import re
import tempfile
import warnings
from pathlib import Path

import numpy as np

from msf3d_minimal.errors import InputFileNotFoundError, InputValueError


def seed_everything(seed: int = 0, deterministic: bool = True) -> None:
    """Seed Python, NumPy and torch (CPU and CUDA) so that a run repeats bit for bit.

    With ``deterministic`` torch is asked for deterministic algorithms (warn-only, so an op
    without a deterministic kernel still runs) and cuDNN autotuning is off.
    """
    import torch  # here, not at the top: msf3d_minimal.eval uses this module without torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)
    os.environ["PYTHONHASHSEED"] = str(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs):
    """Open a temporary file beside ``path``; rename it onto ``path`` only on success.

    An interrupted write therefore never leaves a truncated file behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with open(tmp, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates 0600 files; give the result the permissions of a normal file.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files that killed writes of ``path`` left beside it (a SIGKILL
    during `atomic_open` skips its clean-up; a checkpoint's is ~100 MB). Only names of
    `atomic_open`'s exact pattern for this file are touched; returns the removed paths."""
    path = Path(path)
    pattern = re.compile(rf"\.{re.escape(path.name)}\.[A-Za-z0-9_]{{8}}\.tmp")
    removed = []
    with contextlib.suppress(OSError):  # an unreadable folder: the write itself will say so
        for p in path.parent.iterdir():
            if pattern.fullmatch(p.name) and p.is_file():
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    removed.append(p)
    return removed


def check_writable_dir(folder: str | os.PathLike, what: str = "--out") -> Path:
    """Create ``folder`` if needed and write (then remove) a small file in it, so that an
    unwritable output folder is found before long work, not at its first save. Raises
    `NotWritableError` naming ``what`` and the folder."""
    from msf3d_minimal.errors import NotWritableError

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise NotWritableError(f"{what} {folder} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=folder)
        os.close(fd)
        os.remove(probe)
    except OSError as err:
        raise NotWritableError(f"{what} {folder} is not writable: {err.strerror or err}") from err
    return folder


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write(text)


def atomic_torch_save(obj, path: str | os.PathLike) -> None:
    """``torch.save`` through a temporary file and a rename."""
    import torch

    with atomic_open(path, "wb") as f:
        torch.save(obj, f)


def progress(iterable=None, *, total=None, desc: str = "", quiet: bool = False, **kwargs):
    """A tqdm progress bar on stderr, shown only when stderr is a terminal and not ``quiet``
    (so logs, CI and notebook cells stay clean)."""
    import sys

    from tqdm import tqdm  # (tqdm.auto warns in notebooks without ipywidgets)

    show = not quiet and sys.stderr.isatty()
    return tqdm(iterable, total=total, desc=desc, disable=not show, leave=False, **kwargs)


@contextlib.contextmanager
def numpy_blas_on_one_thread():
    """numpy's OpenBLAS on one thread inside the block (torch keeps its own threads).

    The data pipeline's numpy products are small (points by 4x4 poses, box transforms); after
    each, OpenBLAS's extra workers spin for a while and take the cores from torch's next
    operations. One thread computes the same numbers (the work is split by rows, each row done
    by the same kernel) and a tiny training step is faster: measured on 2 cores, LiDAR 0.225 ->
    0.150 s, fusion 0.42 -> 0.31 s (an augmentation took 10-110 ms, now 4-9 ms)."""
    from threadpoolctl import ThreadpoolController  # (here: the metric's users never need it)

    with ThreadpoolController().select(internal_api="openblas").limit(limits=1):
        yield


@contextlib.contextmanager
def no_gc():
    """Pause Python's cyclic garbage collector while building many small objects (JSON dicts,
    per-box tuples): they hold no cycles, and the collector's repeated scans of the growing heap
    would otherwise take more than half of the parsing time of a large submission."""
    was_on = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_on:
            gc.enable()


def map_forked(fn, args: list) -> list:
    """``[fn(a) for a in args]`` with ``fn(args[0])`` here and each other call in a forked child
    process, all at once: CPU-bound Python work on several cores. Sequential where ``os.fork``
    does not exist (Windows) or this process may use one core only (its CPU affinity; a cgroup
    quota is not seen, there the children just take turns).

    Each child's result comes back pickled through a pipe; an exception raised in a child is
    raised here, a child that died without a result is a ChildProcessError. fn must only compute
    (no threads, no shared files): the children copy this process's memory and leave with
    ``os._exit``, running no clean-up of their own."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if len(args) < 2 or not hasattr(os, "fork") or (cores or 1) < 2:
        return [fn(a) for a in args]
    children = []  # (pid, read end of its result pipe)
    try:
        for a in args[1:]:
            children.append(_fork(fn, a))
        results = [fn(args[0])]
        for pid, fd in children:
            with os.fdopen(fd, "rb", closefd=False) as f:
                payload = f.read()
            if not payload:
                raise ChildProcessError(f"map_forked: child process {pid} died without a result")
            try:
                ok, value = pickle.loads(payload)
            except Exception as e:  # (an exception that pickles but cannot be rebuilt)
                raise RuntimeError(f"map_forked: child process {pid}: {e!r}") from None
            if not ok:
                raise value
            results.append(value)
        return results
    finally:
        for pid, fd in children:  # (a closed pipe ends a child still writing: no hang)
            os.close(fd)
            os.waitpid(pid, 0)


def _fork(fn, arg) -> tuple[int, int]:
    """Start ``fn(arg)`` in a child process; returns (pid, read end of the result pipe)."""
    read_end, write_end = os.pipe()
    try:
        with warnings.catch_warnings():  # Python >= 3.12 warns of forking with threads running
            # (numpy's BLAS pool): the child runs no code that waits on another thread's lock
            warnings.filterwarnings("ignore", "This process .* fork", DeprecationWarning)
            pid = os.fork()
    except BaseException:
        os.close(read_end)
        os.close(write_end)
        raise
    if pid:
        os.close(write_end)
        return pid, read_end
    try:  # the child: never returns into the parent's code
        os.close(read_end)
        try:
            payload = pickle.dumps((True, fn(arg)), protocol=pickle.HIGHEST_PROTOCOL)
        except BaseException as e:  # (sent back to be raised in the parent)
            payload = pickle.dumps((False, RuntimeError(f"in a child process: {e!r}")))
            with contextlib.suppress(Exception):
                payload = pickle.dumps((False, e))
        with os.fdopen(write_end, "wb") as f:
            f.write(payload)
    finally:
        os._exit(0)


def read_json(path: str | Path, what: str = "", expect: type | None = None):
    """Parse a JSON file, with a clear error naming the file (and ``what`` it holds, e.g.
    "splits file"); with ``expect`` (list or dict) a top level of another type is an error too.

    orjson first (about 4x faster than Python's json on a large submission), on the file mapped
    into memory (no copy of it). orjson refuses the bare NaN / Infinity that Python's json (and
    so the devkit) writes, e.g. for GT velocities; a file that holds them is parsed again with
    Python's json, which reads them as float NaN / inf. No other text is accepted by one
    parser and not the other.
    """
    path = Path(path)
    try:
        data = _parse_json(path)
    except InputValueError as err:  # (its message names the file)
        if not what:
            raise
        raise InputValueError(f"{what} is not valid JSON: {err}") from err
    if expect is not None and not isinstance(data, expect):
        kind = "a JSON list" if expect is list else "a JSON object"
        raise InputValueError(
            f"{what or 'the file'} must be {kind}, not {type(data).__name__}: {path}"
        )
    return data


def _parse_json(path: Path):
    """The parse of `read_json`: orjson, Python's json for files with bare NaN / Infinity."""
    import orjson  # here: only the metric's users pay for the import

    if not path.is_file():
        raise InputFileNotFoundError(f"{path}: file not found")
    with open(path, "rb") as f, no_gc():
        if os.fstat(f.fileno()).st_size == 0:
            raise InputValueError(f"{path}: not valid JSON (the file is empty)")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data, memoryview(data) as view:
            try:
                return orjson.loads(view)
            except orjson.JSONDecodeError as e:
                if data[e.pos : e.pos + 3] != b"NaN" and data[e.pos : e.pos + 8] != b"Infinity":
                    raise InputValueError(f"{path}: not valid JSON ({e})") from None
            try:
                return json.loads(data[:])
            except (ValueError, RecursionError) as e:  # an error after the first NaN
                raise InputValueError(f"{path}: not valid JSON ({e})") from e
