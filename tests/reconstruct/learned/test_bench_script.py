"""scripts/bench_learned.py --quick runs end to end and reports every method's figures."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_learned", ROOT / "scripts" / "bench_learned.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_lenslet_periodic_share_sees_a_lenslet_pattern_and_not_noise():
    bench = _bench()
    rng = np.random.default_rng(0)
    noise = rng.random((63, 63))
    grid = np.tile(np.eye(7), (9, 9))
    assert bench.lenslet_periodic_share(grid, (7, 7)) == pytest.approx(1.0)
    assert bench.lenslet_periodic_share(noise, (7, 7)) < 0.1
    assert bench.lenslet_periodic_share(np.zeros((14, 14)), (7, 7)) == 0.0


@pytest.mark.slow
def test_quick_benchmark_reports_every_method(tmp_path):
    report = _bench().main(["--quick", "--out", str(tmp_path)])
    for name in ("fine", "demo"):
        rows = report[name]["mean"]
        assert {"RL 40", "RL best (oracle)", "unrolled", "direct", "truth"} <= rows.keys()
        assert rows["RL best (oracle)"]["nrmse"] <= rows["RL 40"]["nrmse"] + 1e-12
        assert 0 < rows["unrolled"]["time_ratio"] and np.isfinite(rows["direct"]["nrmse"])
    assert (tmp_path / "bench_learned.json").is_file() and (tmp_path / "learned_bench.png").is_file()
