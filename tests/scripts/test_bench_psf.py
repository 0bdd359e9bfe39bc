"""``scripts/bench_psf.py --grids quick --quick`` runs in seconds and reports the coarse-grid table."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

from lfdeconv.simulate import debye

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "bench_psf.py"


def test_quick_grid_benchmark_prints_both_paths_and_the_same_psf(monkeypatch, capsys):
    spec = importlib.util.spec_from_file_location("bench_psf_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.syspath_prepend(str(SCRIPT.parent))  # its _benchutil
    spec.loader.exec_module(module)
    monkeypatch.setattr(sys, "argv", ["bench_psf.py", "--grids", "quick", "--quick"])
    module.main()
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| 7 (= N)") or line.startswith("| 3 |")]
    assert len(rows) == 2, out
    assert all(row.rstrip().endswith("| bit for bit |") for row in rows), out
    assert "3 of 9" in rows[1] and "(2, 3, 3, 21, 21)" in rows[1]
    assert debye.COMPILED_HERMITE and debye.REUSE_BESSEL  # left on
