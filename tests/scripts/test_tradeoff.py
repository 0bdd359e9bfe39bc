"""``scripts/tradeoff.py --replot`` without an earlier run's numbers says which file is missing and what writes it."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "tradeoff.py"


@pytest.fixture(scope="module")
def tradeoff():
    """The script as a module (in this process: no second import of torch)."""
    spec = importlib.util.spec_from_file_location("tradeoff_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _replot(tradeoff, monkeypatch, *args: str, out: Path) -> None:
    monkeypatch.setattr(sys, "argv", ["tradeoff.py", "--out", str(out), "--replot", *args])
    tradeoff.main()


def test_replot_without_saved_numbers_says_what_is_missing_in_one_line(tradeoff, monkeypatch, capsys, tmp_path):
    missing = tmp_path / "earlier" / "tradeoff.json"
    with pytest.raises(SystemExit) as stop:
        _replot(tradeoff, monkeypatch, str(missing), out=tmp_path / "fig")
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert str(missing) in err and f"python scripts/tradeoff.py --out {missing.parent}" in err
    assert not (tmp_path / "fig").exists()


def test_replot_draws_the_saved_curves(tradeoff, monkeypatch, tmp_path):
    rows = [[k, 0.01 * k, 20.0 + k / 10, 0.5 + k / 1000] for k in range(5, 55, 5)]
    saved = tmp_path / "tradeoff.json"
    saved.write_text(json.dumps({"curves": {"RL float32": rows, "Adam float32": rows[::2]}, "title": "t"}))
    _replot(tradeoff, monkeypatch, str(saved), out=tmp_path / "fig")
    assert (tmp_path / "fig" / "tradeoff.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
