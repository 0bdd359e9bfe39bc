"""scripts/train_reconstruct.py: runs from the config and from flags, resume equals an uninterrupted run, seeds repeat."""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from lfdeconv.io import read_volume
from lfdeconv.config.schema import ConfigError

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "train_reconstruct.py"
CONFIG = REPO / "configs" / "train_reconstruct.yaml"

# a tiny problem: 2 depths, 3 x 3 classes, 7 x 7 kernels, a 15 x 15 image; one thread so runs repeat bit for bit
TINY = ["--set", "synthetic.psf_shape=[2, 3, 3, 7, 7]", "--set", "synthetic.image_shape=[15, 15]",
        "--set", "synthetic.beads=3", "--set", "train.threads=1", "--set", "synthetic.psf=random"]


def run_script(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=120, cwd=REPO)
    if check and proc.returncode != 0:
        raise AssertionError(f"script failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def script_module():
    spec = importlib.util.spec_from_file_location("train_reconstruct", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["train_reconstruct"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """One full run of 12 steps (checkpoints every 4), shared by the tests below."""
    out = tmp_path_factory.mktemp("full")
    proc = run_script("--config", str(CONFIG), *TINY, "--steps", "12", "--log-every", "3", "--checkpoint-every", "4",
                      "--seed", "7", "--output-dir", str(out))
    return out, proc


def test_runs_from_the_config_with_logs_checkpoints_and_a_tiff(uninterrupted):
    out, proc = uninterrupted
    steps_logged = [line.split()[1] for line in proc.stdout.splitlines() if line.startswith("step ")]
    assert steps_logged == ["3/12", "6/12", "9/12", "12/12"]
    volume, info = read_volume(out / "reconstruction.tif")
    assert volume.shape == (2, 15, 15) and info.axes == "ZYX" and volume.dtype == np.float32
    assert np.isfinite(volume).all() and volume.min() >= 0
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["last.pt", "step_000004.pt", "step_000008.pt",
                                                                       "step_000012.pt"]
    history = json.loads((out / "history.json").read_text())
    assert len(history["loss"]) == 12 and history["loss"][-1] < history["loss"][0]
    ckpt = torch.load(out / "checkpoints" / "step_000008.pt", weights_only=False)
    assert ckpt["step"] == 8 and set(ckpt) >= {"model", "optimizer", "scheduler", "rng", "history", "config"}
    assert set(ckpt["rng"]) == {"torch", "numpy", "python"}
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["seed"] == 7 and saved["train"]["steps"] == 12 and saved["synthetic"]["image_shape"] == [15, 15]


def test_resume_from_a_checkpoint_equals_the_uninterrupted_run(uninterrupted, tmp_path):
    full, _ = uninterrupted
    common = ["--config", str(CONFIG), *TINY, "--steps", "12", "--log-every", "3", "--checkpoint-every", "4",
              "--seed", "7", "--output-dir", str(tmp_path)]
    first = run_script(*common, "--stop-after", "5")
    assert "stopped after step 5 of 12" in first.stdout and not (tmp_path / "reconstruction.tif").exists()
    second = run_script(*common, "--resume", str(tmp_path / "checkpoints" / "step_000005.pt"))
    assert "resumed from" in second.stdout
    a, _ = read_volume(full / "reconstruction.tif")
    b, _ = read_volume(tmp_path / "reconstruction.tif")
    assert np.array_equal(a, b)
    h_full = json.loads((full / "history.json").read_text())
    h_resumed = json.loads((tmp_path / "history.json").read_text())
    assert h_full["loss"] == h_resumed["loss"] and h_full["lr"] == h_resumed["lr"]


def test_same_seed_repeats_and_another_seed_differs(uninterrupted, tmp_path):
    full, _ = uninterrupted
    common = [*TINY, "--steps", "12", "--log-every", "3", "--checkpoint-every", "4"]
    run_script(*common, "--seed", "7", "--output-dir", str(tmp_path / "same"))
    run_script(*common, "--seed", "8", "--output-dir", str(tmp_path / "other"))
    a, _ = read_volume(full / "reconstruction.tif")
    same, _ = read_volume(tmp_path / "same" / "reconstruction.tif")
    other, _ = read_volume(tmp_path / "other" / "reconstruction.tif")
    assert np.array_equal(a, same)
    assert not np.allclose(a, other)


def test_flags_override_the_config_and_bad_keys_are_named(tmp_path):
    proc = run_script("--no-config", *TINY, "--optimizer", "lbfgs", "--steps", "2", "--scheduler", "constant",
                      "--nonnegativity", "softplus", "--tv", "0.01", "--output-dir", str(tmp_path / "flags"))
    assert "optimizer LBFGS lr 1" in proc.stdout and "nonnegativity=softplus" in proc.stdout and "tv=0.01" in proc.stdout
    saved = yaml.safe_load((tmp_path / "flags" / "config.yaml").read_text())
    assert saved["optimizer"]["name"] == "lbfgs" and saved["model"]["regularizer"]["tv"] == 0.01
    bad = run_script("--set", "model.nonneg=exp", "--output-dir", str(tmp_path / "bad"), check=False)
    assert bad.returncode == 2 and "model.nonneg" in bad.stderr
    # refusing to overwrite a finished run
    again = run_script("--no-config", *TINY, "--steps", "2", "--output-dir", str(tmp_path / "flags"), check=False)
    assert again.returncode == 2 and "already exists" in again.stderr


def test_shipped_config_equals_the_defaults(script_module):
    assert script_module.load_config(CONFIG) == script_module.RunConfig()


def test_config_errors_name_the_key(script_module, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("optimizer:\n  name: adam\n  learning_rate: 0.1\n")
    with pytest.raises(ConfigError, match="optimizer.learning_rate"):
        script_module.load_config(bad)
    with pytest.raises(ConfigError, match="model.nonnegativity"):
        script_module.load_config(None, [("model.nonnegativity", "relu")])
    with pytest.raises(ConfigError, match="data"):
        script_module.load_config(None, [("data.psf", "H.npz")])  # psf without image


def test_resume_refuses_a_changed_problem(script_module, uninterrupted, tmp_path):
    full, _ = uninterrupted
    cfg = script_module.load_config(CONFIG, [("synthetic.psf_shape", [2, 3, 3, 7, 7]), ("synthetic.image_shape", [15, 15]),
                                             ("synthetic.beads", 3), ("train.threads", 1), ("seed", 7),
                                             ("model.nonnegativity", "softplus"), ("output_dir", str(tmp_path))])
    with pytest.raises(ConfigError, match="model.nonnegativity"):
        script_module.run(cfg, resume=full / "checkpoints" / "step_000004.pt")


def test_synthetic_problem_is_seeded_and_nonnegative(script_module):
    cfg = dataclasses.replace(script_module.SyntheticConfig(), psf_shape=(2, 3, 3, 7, 7), image_shape=(12, 13))
    a = script_module.synthetic_problem(cfg, 3, torch.float64)
    b = script_module.synthetic_problem(cfg, 3, torch.float64)
    c = script_module.synthetic_problem(cfg, 4, torch.float64)
    assert torch.equal(a.image, b.image) and torch.equal(a.projector.H, b.projector.H)
    assert not torch.equal(a.image, c.image)
    assert a.image.shape == (12, 13) and float(a.projector.H.min()) >= 0 and float(a.truth.min()) >= 0
    assert float(a.projector.forward_project(a.truth).sum()) == pytest.approx(cfg.photons)
