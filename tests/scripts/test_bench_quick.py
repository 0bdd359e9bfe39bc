"""``scripts/bench_rl_loop.py --quick`` and ``scripts/bench_build.py --quick`` run in seconds and print their tables."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / script), *args], capture_output=True, text=True,
                          cwd=ROOT / "scripts", timeout=600)


def _table_rows(stdout: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip("|").split("|")] for line in stdout.splitlines()
            if line.startswith("| this tree")]


def test_rl_loop_quick_prints_alone_and_in_rl_per_case():
    done = _run("bench_rl_loop.py", "--quick", "--threads", "1")
    assert done.returncode == 0, done.stderr
    rows = _table_rows(done.stdout)
    cases = [r for r in rows if r[2]]  # rows with times (the last is the ratio of the two cases)
    assert [r[1] for r in cases] == ["small s=2", "small s=5"]
    for r in cases:
        forward, back, iteration, ratio = (float(v.split()[0]) for v in (r[2], r[3], r[4], r[6]))
        assert forward > 0 and back > 0 and iteration > 0
        assert float(r[2].split("/")[1]) > 0 and float(r[3].split("/")[1]) > 0  # the calls inside RL
        assert float(r[5]) == pytest.approx(iteration - forward - back, abs=0.02)
        assert ratio == pytest.approx(iteration / (forward + back), rel=0.1, abs=0.02)
    assert "MACs 6.25" in rows[-1][4]  # (5 / 2)² voxels per lenslet


def test_build_quick_prints_the_ratios_and_bytes():
    done = _run("bench_build.py", "--quick", "--threads", "1")
    assert done.returncode == 0, done.stderr
    (row,) = _table_rows(done.stdout)
    assert "×" in row[2] and "×" in row[3]
    both_nbytes, shared_nbytes = (float(row[k].split("/")[0]) for k in (4, 5))
    assert 0 < shared_nbytes < both_nbytes
    assert row[5].endswith("(0.35×)")  # the forward weight alone, against H and two weights
