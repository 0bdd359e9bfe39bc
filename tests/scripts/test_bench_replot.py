"""``scripts/bench_projector.py --replot`` draws the saved table's figure without measuring."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "bench_projector.py"


def _replot(table: Path, figure: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--replot", str(table), "--figure", str(figure)],
                          capture_output=True, text=True, cwd=ROOT / "scripts", timeout=120)


def test_replot_draws_the_saved_table(tmp_path):
    figure = tmp_path / "table.png"
    done = _replot(ROOT / "docs" / "projector_table.md", figure)
    assert done.returncode == 0, done.stderr
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert figure.stat().st_size > 20_000  # four annotated panels, not an empty canvas


def test_replot_of_a_file_without_rows_says_so(tmp_path):
    table = tmp_path / "empty.md"
    table.write_text("no table here\n", encoding="utf-8")
    done = _replot(table, tmp_path / "x.png")
    assert done.returncode != 0
    assert "no rows of a --table output" in done.stderr
    assert not (tmp_path / "x.png").exists()
