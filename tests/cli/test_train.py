"""``lfdeconv train``: end to end on a tiny config (a small PSF file, 12 x 12 images, a few steps), resume,
the refusal to overwrite an earlier training, bad keys named, progress on and off a terminal."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lfdeconv.cli.app import main
from lfdeconv.io import write_psf
from tests.cli.test_cli import cli

TINY = """\
data:
  psf: {file: h.npz}
  depths_um: [-2.0, 2.0]
  voxel_um: [1.5, 1.5]
  image_size: [12, 12]
  scenes: {kinds: [beads, blobs], count: [1, 3]}
  batch_size: 2
model: {kind: unrolled, steps: 1, channels: 2, layers: 1}
optimizer: {lr: 1.0e-2}
steps: 4
checkpoint_every: 2
log_every: 2
device: cpu
threads: 1
evaluation: {scenes: 1, rl_iterations: 3}
output: {dir: out}
"""


@pytest.fixture
def tiny(tmp_path: Path, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A train config with a small random PSF file beside it (2 depths, 3 x 3 classes, 7 x 7 kernels), in the
    working folder (``output.dir`` is relative to it)."""
    monkeypatch.chdir(tmp_path)
    write_psf(tmp_path / "h.npz", rng.random((2, 3, 3, 7, 7)).astype(np.float32), "H", depths_um=[-2.0, 2.0])
    (tmp_path / "tiny.yaml").write_text(TINY)
    return tmp_path / "tiny.yaml"


def weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def digests(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_train_end_to_end_writes_the_model_metrics_config_and_checkpoints(tiny):
    r = cli("train", str(tiny), "--set", "output.dir=run", cwd=tiny.parent)
    assert r.returncode == 0, r.stderr
    out = tiny.parent / "run"
    assert {p.name for p in out.iterdir()} >= {"model.pt", "metrics.json", "config.yaml", "checkpoints"}
    assert {p.name for p in (out / "checkpoints").iterdir()} >= {"step_000002.pt", "step_000004.pt", "last.pt"}
    # off a terminal: a log line every log_every steps, no progress bar
    assert "step 2/4: loss" in r.stdout and "step 4/4: loss" in r.stdout and "\r" not in r.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps_done"] == 4 and [h["step"] for h in metrics["history"]] == [1, 2, 3, 4]
    assert metrics["model"].items() >= {"kind": "unrolled", "steps": 1, "shared": False, "channels": 2,
                                        "layers": 1}.items()
    assert metrics["geometry"]["depths_um"] == [-2.0, 2.0] and metrics["steps_per_s"] > 0
    ev = metrics["evaluation"]
    assert ev["scenes"] == 1 and ev["inverse_crime"] and np.isfinite(ev["nrmse_ratio"])
    from lfdeconv.reconstruct.learned.model_file import read_model_info

    info = read_model_info(out / "model.pt")
    assert info["geometry"]["psf_sha256"] == metrics["geometry"]["psf_sha256"]
    config = (out / "config.yaml").read_text()
    assert "lfdeconv_version" in config and "command:" in config


def test_an_earlier_training_is_refused_kept_and_replaced_only_with_overwrite(tiny, capsys):
    out = tiny.parent / "out"
    assert main(["-q", "train", str(tiny)]) == 0
    before = digests(out)
    assert main(["-q", "train", str(tiny)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "holds an earlier training" in err and "--resume" in err and \
        "--overwrite" in err, err
    assert digests(out) == before  # nothing was touched
    assert main(["-q", "train", str(tiny), "--resume", "--overwrite"]) == 2
    assert "give one" in capsys.readouterr().err
    (out / "checkpoints" / "step_000004.pt").unlink()
    (out / "notes.txt").write_text("mine")
    assert main(["-q", "train", str(tiny), "--overwrite", "--set", "steps=2"]) == 0
    names = {p.name for p in (out / "checkpoints").iterdir()}
    assert "step_000004.pt" not in names and "step_000002.pt" in names  # the earlier checkpoints are replaced
    assert (out / "notes.txt").read_text() == "mine"  # what the training did not write is left alone
    assert json.loads((out / "metrics.json").read_text())["steps_done"] == 2


def test_resume_after_a_stop_gives_the_uninterrupted_weights_bit_for_bit(tiny, capsys):
    assert main(["-q", "train", str(tiny), "--set", "output.dir=whole"]) == 0
    assert main(["train", str(tiny), "--set", "output.dir=pieces", "--stop-after", "2"]) == 0
    stopped = capsys.readouterr().out
    pieces = tiny.parent / "pieces"
    assert "stopped after step 2 of 4" in stopped and not (pieces / "model.pt").exists()
    assert (pieces / "checkpoints" / "last.pt").is_file()
    # a changed config is refused by name; where the outputs go and the threads may change
    assert main(["-q", "train", str(tiny), "--set", "output.dir=pieces", "--resume", "--set", "seed=1"]) == 2
    err = capsys.readouterr().err
    assert "the config differs" in err and "in seed;" in err, err
    assert main(["train", str(tiny), "--set", "output.dir=pieces", "--resume", "--threads", "1"]) == 0
    assert "resumed at step 2 of 4" in capsys.readouterr().out
    whole, resumed = weights(tiny.parent / "whole" / "model.pt"), weights(pieces / "model.pt")
    assert whole.keys() == resumed.keys() and all(torch.equal(whole[k], resumed[k]) for k in whole)
    history = json.loads((pieces / "metrics.json").read_text())["history"]
    assert history == json.loads((tiny.parent / "whole" / "metrics.json").read_text())["history"]


def test_resume_without_a_training_is_refused(tiny, capsys):
    assert main(["-q", "train", str(tiny), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "no training to continue" in err and "without --resume" in err


@pytest.mark.parametrize("override, message", [
    ("model.stepz=3", "unknown key model.stepz; allowed keys in model"),
    ("data.scenes.kinds=[cells]", "data.scenes.kinds[0]: 'cells' is not allowed"),
    ("optimizer.lr=-1", "optimizer.lr: must be > 0"),
])
def test_a_bad_key_is_named_in_one_line_before_any_work(tiny, capsys, override, message):
    assert main(["train", str(tiny), "--set", override]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and len(captured.err.strip().splitlines()) == 1
    assert message in captured.err and "tiny.yaml" in captured.err
    assert not (tiny.parent / "out").exists()


def test_progress_is_a_bar_on_a_terminal_and_log_lines_off_one(capsys):
    from lfdeconv.pipeline.train import TrainingProgress

    off = TrainingProgress(6, log_every=3, quiet=False, terminal=False)
    for step in range(3, 7):  # a resumed training: its first step is 3
        off(step, 6, {"loss": 1.0 / step, "lr": 1e-3})
    off.close()
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "resumed at step 2 of 6"
    assert [line.split(":")[0] for line in lines[1:]] == ["step 3/6", "step 6/6"] and off.steps_per_s > 0
    on = TrainingProgress(6, log_every=3, quiet=False, terminal=True)
    on(1, 6, {"loss": 0.5, "lr": 1e-3})
    on.close()
    captured = capsys.readouterr()
    assert "step 1/6" not in captured.out and "training" in captured.err  # the bar, on stderr
    quiet = TrainingProgress(6, log_every=1, quiet=True, terminal=False)
    quiet(1, 6, {"loss": 0.5, "lr": 1e-3})
    assert capsys.readouterr() == ("", "")


def test_the_time_limit_stops_the_training_and_writes_the_model_of_its_last_step(tiny, capsys):
    assert main(["train", str(tiny), "--set", "steps=50", "--set", "time_limit_s=0.001",
                 "--set", "evaluation.scenes=0"]) == 0
    assert "time limit 0.001 s reached after step 1 of 50" in capsys.readouterr().out
    metrics = json.loads((tiny.parent / "out" / "metrics.json").read_text())
    assert metrics["time_limited"] and metrics["steps_done"] == 1 and len(metrics["history"]) == 1
    assert metrics["evaluation"] is None and (tiny.parent / "out" / "model.pt").is_file()
