"""``scripts/bench_quality.py --quick``: the whole simulated bench on a tiny geometry writes its table,
figure and JSON, with the figures it promises (truth agreement, native plane, harmonics, time)."""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "bench_quality.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_quality_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


def test_quick_bench_writes_table_figure_and_json(bench, tmp_path):
    out = tmp_path / "q" / "quality"
    assert bench.main(["--quick", "--out", str(out)]) == 0
    record = json.loads(out.with_suffix(".json").read_text())
    rows = record["rows"]
    names = {r["method"] for r in rows}
    assert {"RL 30", "RL 30 + antialias"} <= names and {r["scene"] for r in rows} == {"shell", "uniform_slab"}
    for r in rows:
        assert -1 <= r["pearson"] <= 1 and r["nrmse"] >= 0 and r["seconds"] > 0
        assert len(r["pearson_planes"]) == 3 and r["native_planes"] == [1]
        assert 0 <= r["harmonic_share_native"] <= 1 and math.isfinite(r["native_ratio"])
        assert "native_ratio" in r["truth"]
    reference = [r for r in rows if r["method"] == "RL 30"]
    assert all(r["time_vs_rl30"] == 1.0 for r in reference)
    # the anti-aliasing filter removes the lenslet grid from the reconstructed uniform slab
    slab = {r["method"]: r for r in rows if r["scene"] == "uniform_slab"}
    assert slab["RL 30 + antialias"]["harmonic_share_native"] < slab["RL 30"]["harmonic_share_native"]
    table = out.with_suffix(".md").read_text()
    assert table.startswith("| optics | scene | method | Pearson |") and table.count("\n") == len(rows) + 2
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
