"""`utils.map_forked`: calls run in child processes, results come back in order, a child's
exception is raised in the parent, and without fork the calls run here, one after another."""

from __future__ import annotations

import os

import numpy as np
import pytest

from msf3d_minimal import utils
from msf3d_minimal.errors import InputValueError


def where_and_square(x):
    return os.getpid(), np.arange(x) ** 2


def fail_on_odd(x):
    if x % 2:
        raise InputValueError(f"odd input {x}")
    return x


@pytest.mark.skipif(not hasattr(os, "fork"), reason="os.fork is POSIX only")
def test_results_in_order_each_from_its_own_process(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    out = utils.map_forked(where_and_square, [3, 100_000, 5])
    pids = [pid for pid, _ in out]
    assert pids[0] == os.getpid() and len(set(pids)) == 3
    for (_, got), n in zip(out, [3, 100_000, 5]):  # (100k squares: more than a pipe's buffer)
        assert np.array_equal(got, np.arange(n) ** 2)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="os.fork is POSIX only")
def test_a_childs_exception_is_raised_here(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    with pytest.raises(InputValueError, match="odd input 3"):
        utils.map_forked(fail_on_odd, [2, 3])
    with pytest.raises(InputValueError, match="odd input 1"):  # (here; the child is reaped)
        utils.map_forked(fail_on_odd, [1, 2])


def exit_in_child(parent):
    if os.getpid() != parent:
        os._exit(1)
    return parent


@pytest.mark.skipif(not hasattr(os, "fork"), reason="os.fork is POSIX only")
def test_a_child_that_dies_is_a_child_process_error(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    with pytest.raises(ChildProcessError, match="died without a result"):
        utils.map_forked(exit_in_child, [os.getpid(), os.getpid()])


@pytest.mark.skipif(not hasattr(os, "fork"), reason="os.fork is POSIX only")
def test_keyboard_interrupt_in_a_child_is_raised_as_itself(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    with pytest.raises(KeyboardInterrupt):
        utils.map_forked(interrupt_in_child, [os.getpid(), os.getpid()])


def interrupt_in_child(parent):
    if os.getpid() != parent:
        raise KeyboardInterrupt
    return parent


@pytest.mark.parametrize("cores", [1, 2])
def test_without_fork_or_with_one_core_the_calls_run_here(monkeypatch, cores):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cores)), raising=False)
    if cores == 2:
        monkeypatch.delattr(os, "fork", raising=False)
    out = utils.map_forked(where_and_square, [2, 4])
    assert [pid for pid, _ in out] == [os.getpid()] * 2
    assert [len(sq) for _, sq in out] == [2, 4]
