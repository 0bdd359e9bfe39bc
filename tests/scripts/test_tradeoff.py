"""``scripts/tradeoff.py --replot`` without an earlier run's numbers says which file is missing and what writes it."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "tradeoff.py"


def _replot(*args: str, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--replot", *args],
                          capture_output=True, text=True, cwd=ROOT / "scripts", timeout=120)


def test_replot_without_saved_numbers_says_what_is_missing_in_one_line(tmp_path):
    missing = tmp_path / "earlier" / "tradeoff.json"
    done = _replot(str(missing), out=tmp_path / "fig")
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
    assert str(missing) in done.stderr and f"python scripts/tradeoff.py --out {missing.parent}" in done.stderr
    assert not (tmp_path / "fig").exists()


def test_replot_draws_the_saved_curves(tmp_path):
    rows = [[k, 0.01 * k, 20.0 + k / 10, 0.5 + k / 1000] for k in range(5, 55, 5)]
    saved = tmp_path / "tradeoff.json"
    saved.write_text(json.dumps({"curves": {"RL float32": rows, "Adam float32": rows[::2]}, "title": "t"}))
    done = _replot(str(saved), out=tmp_path / "fig")
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "fig" / "tradeoff.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
