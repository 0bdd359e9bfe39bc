"""A run locks its output at the start; SIGTERM stops it in one line, keeping what it says and no staging folder."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lfdeconv.cli.app import main
from lfdeconv.io.atomic import HOST, LOCK_NAME, OutputLock, OutputLockedError, read_holder, this_holder
from lfdeconv.io.zarr_store import MANIFEST

from tests.pipeline.test_series import _hidden, _series, _tree


@pytest.fixture
def other_process():
    """A live process that is not this one (its pid holds locks in the tests)."""
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield proc
    proc.kill()
    proc.wait()


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_lock_is_exclusive_names_its_holder_and_a_stale_one_is_taken_over(tmp_path, other_process):
    with OutputLock(tmp_path / "a" / "b") as lock:
        assert read_holder(lock.path) == this_holder() and lock.took_over is None
        with pytest.raises(OutputLockedError, match=f"in use by process {os.getpid()} on {HOST}"):
            OutputLock(tmp_path / "a" / "b").acquire()
    assert not (tmp_path / "a").exists()  # the folders made for the lock go with it, when empty
    lock_file = tmp_path / LOCK_NAME
    lock_file.write_text(f"{HOST} {other_process.pid} -\n")
    with pytest.raises(OutputLockedError, match=f"process {other_process.pid}"):
        OutputLock(tmp_path).acquire()
    assert lock_file.read_text() == f"{HOST} {other_process.pid} -\n"  # a refused taker leaves it alone
    lock_file.write_text(f"{HOST} {other_process.pid} 1\n")  # the pid now names a later process: stale
    with OutputLock(tmp_path) as lock:
        assert lock.took_over is not None and lock.took_over.pid == other_process.pid
    dead = _dead_pid()
    lock_file.write_text(f"{HOST} {dead}\n")  # the former format, without the start time
    with OutputLock(tmp_path) as lock:
        assert lock.took_over.pid == dead and read_holder(lock_file) == this_holder()
    assert not lock_file.exists() and os.listdir(tmp_path) == []
    lock_file.write_text(f"elsewhere {other_process.pid} -\n")  # another machine's: never taken over
    with pytest.raises(OutputLockedError, match="on elsewhere"):
        OutputLock(tmp_path).acquire()


@pytest.mark.parametrize("fmt", ["zarr", "tiff"])
def test_a_second_run_into_a_held_output_is_refused_at_once_in_one_line(tmp_path, rng, capsys, monkeypatch,
                                                                        other_process, fmt):
    import lfdeconv.pipeline.psf_source as psf_source

    cfg = _series(tmp_path, rng, n_frames=2)
    assert main(["run", str(cfg), "--workers", "0"]) == 0
    (tmp_path / "out" / LOCK_NAME).write_text(f"{HOST} {other_process.pid} -\n")
    before = _tree(tmp_path / "out")
    monkeypatch.setattr(psf_source, "load_psf", lambda *a, **k: pytest.fail("read the PSF before refusing"))
    capsys.readouterr()
    args = ["--resume", "--workers", "0"] if fmt == "zarr" else ["--set", "output.format=tiff", "--overwrite"]
    assert main(["run", str(cfg), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"in use by process {other_process.pid} on {HOST}" in err
    assert _tree(tmp_path / "out") == before


def test_a_stale_lock_of_a_killed_run_is_taken_over_with_a_note(tmp_path, rng, capsys):
    cfg = _series(tmp_path, rng, n_frames=2)
    (tmp_path / "out").mkdir()
    dead = _dead_pid()
    (tmp_path / "out" / LOCK_NAME).write_text(f"{HOST} {dead} -\n")
    assert main(["run", str(cfg), "--workers", "0"]) == 0
    assert f"took over the lock of process {dead} on {HOST}, which has ended" in capsys.readouterr().out
    assert _hidden(tmp_path / "out") == []


def _start(cfg: Path, *args: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "lfdeconv", "run", str(cfg), *args], cwd=cfg.parent, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(condition, proc: subprocess.Popen, seconds: float = 120) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and proc.poll() is None:
        if condition():
            return
        time.sleep(0.01)
    pytest.fail("the run ended (or never got there) before it could be stopped; make its frames slower")


def _done(manifest: Path) -> int:
    return manifest.read_text().count('"status": "done"') if manifest.is_file() else 0


def test_sigterm_stops_a_series_in_one_line_keeping_its_frames_for_resume(tmp_path, rng):
    n = 8
    cfg = _series(tmp_path, rng, n_frames=n, size=(30, 30), iterations=60)
    manifest = tmp_path / "out" / "volume.zarr" / MANIFEST
    run = _start(cfg, "--workers", "0")
    _wait_for(lambda: _done(manifest) >= 1, run)
    run.send_signal(signal.SIGTERM)
    _, err = run.communicate(timeout=60)
    assert run.returncode == 143, err
    done = _done(manifest)
    assert 1 <= done < n
    assert err.strip() == (f"lfdeconv run: stopped by SIGTERM; {done} of {n} frames are kept in "
                           f"{tmp_path / 'out' / 'volume.zarr'}; run again with --resume to finish it")
    assert _hidden(tmp_path / "out") == []  # the lock is released
    assert main(["run", str(cfg), "--workers", "0", "--resume"]) == 0


def test_sigterm_during_an_overwrite_keeps_the_old_store_and_leaves_no_staging_store(tmp_path, rng):
    cfg = _series(tmp_path, rng, n_frames=6, size=(30, 30), iterations=60)
    assert main(["run", str(cfg), "--workers", "0", "--set", "reconstruction.iterations=1"]) == 0
    store = tmp_path / "out" / "volume.zarr"
    before = _tree(store)
    run = _start(cfg, "--workers", "0", "--overwrite")
    staged = lambda: [p for p in (tmp_path / "out").glob(".volume.zarr.lfd*") if _done(p / MANIFEST) >= 1]  # noqa: E731
    _wait_for(lambda: bool(staged()), run)
    run.send_signal(signal.SIGTERM)
    _, err = run.communicate(timeout=60)
    assert run.returncode == 143, err
    assert err.strip() == f"lfdeconv run: stopped by SIGTERM; {store} is kept as it was; the new store was removed"
    assert _tree(store) == before and _hidden(tmp_path / "out") == []


def test_sigterm_stops_a_tiff_run_and_removes_its_staging_folder(tmp_path, rng):
    cfg = _series(tmp_path, rng, n_frames=6, size=(30, 30), iterations=400)
    out = tmp_path / "out"
    run = _start(cfg, "--set", "output.format=tiff")
    _wait_for(lambda: out.is_dir() and any(p.name.startswith(".lfdeconv-staging") for p in out.iterdir()), run)
    time.sleep(0.5)
    run.send_signal(signal.SIGTERM)
    _, err = run.communicate(timeout=60)
    assert run.returncode == 143, err
    assert err.strip() == (f"lfdeconv run: stopped by SIGTERM; nothing was written to {out} (a run publishes its "
                           "outputs together, at the end)")
    assert not out.exists() or list(out.iterdir()) == []
