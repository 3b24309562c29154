"""Every benchmark script runs once in its quick mode, so that none of them rots.

The scripts print tables of ratios against a reference measured in the same run; their
numbers are never asserted here (timings flake), only that they run and print a table.
"""

import subprocess
import sys
from pathlib import Path

import pytest

BENCH = sorted((Path(__file__).parent / "benchmarks").glob("bench_*.py"))


@pytest.mark.parametrize("script", BENCH, ids=[p.stem for p in BENCH])
def test_benchmark_quick_mode(script):
    proc = subprocess.run(
        [sys.executable, str(script), "--quick"], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, f"{script.name} failed:\n{proc.stdout}\n{proc.stderr}"
    assert "|" in proc.stdout, f"{script.name} printed no table:\n{proc.stdout}"
