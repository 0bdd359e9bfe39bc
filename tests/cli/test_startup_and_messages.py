"""The command line starts fast, prints warnings in one line, quotes its provenance, and reads more inputs
(a .npy PSF, a series store), with warnings for doubtful ones (a .mat PSF without voxel size, a
dark frame brighter than the frame, saturated pixels)."""
from __future__ import annotations

import os
import shlex
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.io

import lfdeconv.core.resources as resources
from lfdeconv.cli.app import main
from lfdeconv.io import read_psf, write_image, write_psf

REPO = Path(__file__).resolve().parents[2]


def _python(*code_or_args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, *code_or_args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120)


def test_version_and_help_do_not_import_torch_numpy_or_scipy(tmp_path):
    code = ("import sys, runpy\nsys.argv = ['lfdeconv', {args}]\n"
            "try:\n    runpy.run_module('lfdeconv', run_name='__main__')\nexcept SystemExit as e:\n"
            "    assert not e.code, e.code\n"
            "heavy = [m for m in ('torch', 'numpy', 'scipy', 'matplotlib', 'tifffile') if m in sys.modules]\n"
            "print('HEAVY', heavy)\n")
    for args in ("'--version'", "'--help'", "'run', '--help'", "'transpose', '--help'", "'info', '--help'"):
        r = _python("-c", code.format(args=args), cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        assert "HEAVY []" in r.stdout, (args, r.stdout)
    r = _python("-m", "lfdeconv", "--version", cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.strip().startswith("lfdeconv ")


def test_import_lfdeconv_is_lazy_and_keeps_the_public_names():
    r = _python("-c", "import sys, lfdeconv; assert 'torch' not in sys.modules; "
                "from lfdeconv import transpose_psf, LightFieldProjector, io; import lfdeconv.io as i; "
                "assert lfdeconv.transpose_psf is transpose_psf and io is i; "
                "assert set(lfdeconv.__all__) <= set(dir(lfdeconv)); "
                "assert all(getattr(lfdeconv, n) is not None for n in lfdeconv.__all__); print('ok')", cwd=REPO)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr


def test_python_warnings_print_as_one_line_without_source(capsys, monkeypatch):
    from lfdeconv.cli.app import build_parser

    def warn_then_fail(args):
        warnings.warn("something doubtful\nover two lines", UserWarning)
        return 0

    parser = build_parser()
    monkeypatch.setattr("lfdeconv.cli.app.build_parser", lambda: _with_func(parser, "info", warn_then_fail))
    assert main(["info", "x.npz"]) == 0
    err = capsys.readouterr().err
    assert err == "lfdeconv info: warning: something doubtful; over two lines\n"


def _with_func(parser, command, func):
    import argparse

    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    sub.set_defaults(func=func)
    return parser


def test_an_existing_output_names_only_the_command_line_option(tmp_path, capsys, rng):
    write_psf(tmp_path / "h.npz", rng.random((1, 2, 2, 3, 3)).astype(np.float32), "H")
    (tmp_path / "ht.npz").write_bytes(b"keep")
    assert main(["transpose", str(tmp_path / "h.npz"), "-o", str(tmp_path / "ht.npz")]) == 2
    err = capsys.readouterr().err
    assert "pass --overwrite" in err and "overwrite=True" not in err
    assert (tmp_path / "ht.npz").read_bytes() == b"keep"


def test_the_recorded_command_line_is_shell_quoted(monkeypatch):
    from lfdeconv.config.run_config import command_line

    argv = ["/usr/bin/lfdeconv", "run", "my config.yaml", "--set", "output.dir=runs/a b", "--set", "x='y'"]
    monkeypatch.setattr(sys, "argv", argv)
    line = command_line()
    assert shlex.split(line) == ["lfdeconv", *argv[1:]]


def test_a_npy_psf_is_read_as_h_and_described(tmp_path, rng, capsys):
    H = rng.random((2, 3, 3, 5, 5)).astype(np.float32)
    np.save(tmp_path / "H.npy", H)
    back, psf = read_psf(tmp_path / "H.npy")
    assert np.array_equal(back, H) and psf.kind == "H" and psf.format == "npy"
    assert main(["info", str(tmp_path / "H.npy")]) == 0
    out = capsys.readouterr().out
    assert "holds:   H" in out and "shape:   (2, 3, 3, 5, 5)" in out and "(npy, memory-mapped)" in out
    np.save(tmp_path / "bad.npy", H[0])
    assert main(["info", str(tmp_path / "bad.npy")]) == 2
    assert "5 dimensions" in capsys.readouterr().err
    # written PSFs stay .npz (which records the kind, axes and depths)
    assert main(["transpose", str(tmp_path / "H.npy"), "-o", str(tmp_path / "Ht.npy")]) == 2
    assert "not .npy" in capsys.readouterr().err


def test_info_describes_a_series_store(tmp_path, capsys):
    from lfdeconv.io.zarr_store import VolumeSeriesStore

    with VolumeSeriesStore.create(tmp_path / "volume.zarr", 3, (2, 4, 5), (1.5, 0.25, 0.25), "abc123", "0.1.0") as st:
        st.write_frame(0, np.ones((2, 4, 5), np.float32))
        st.mark_failed(2, "bad frame")
    assert main(["info", str(tmp_path / "volume.zarr")]) == 0
    out = capsys.readouterr().out
    assert "OME-Zarr series store" in out and "(3, 2, 4, 5)" in out and "axes tzyx" in out
    assert "1.5 x 0.25 x 0.25 um" in out and "1 of 3 done, 1 failed" in out and "bad frame" in out
    assert main(["info", str(tmp_path / "volume.zarr"), "--plot"]) == 2


def _run_config(tmp_path: Path, psf_name: str, extra: str = "") -> Path:
    cfg = tmp_path / "run.yaml"
    cfg.write_text(f"psf: {{file: {psf_name}}}\nscene: {{background: 1.0}}\nreconstruction: {{method: rl, iterations: 1}}\n"
                   f"data: {{images: [img.tif]}}\noutput: {{dir: {tmp_path / 'out'}, figure: null}}\n{extra}")
    return cfg


def test_a_mat_psf_without_voxel_size_warns_and_says_how_to_set_it(tmp_path, rng, capsys):
    H = np.zeros((2, 3, 3, 5, 5), np.float64)
    H[..., 1:4, 1:4] = rng.random((2, 3, 3, 3, 3))
    scipy.io.savemat(tmp_path / "H.mat", {"H": H.transpose(3, 4, 1, 2, 0)})
    write_image(tmp_path / "img.tif", rng.poisson(20.0, size=(9, 12)).astype(np.float32))
    assert main(["run", str(_run_config(tmp_path, "H.mat"))]) == 0
    err = capsys.readouterr().err
    warning = [line for line in err.splitlines() if "records no voxel size" in line]
    assert len(warning) == 1 and warning[0].startswith("lfdeconv run: warning: psf.file:")
    assert "scene.voxel_um" in warning[0]
    # with the voxel size given, no warning
    assert main(["run", str(_run_config(tmp_path, "H.mat", "")), "--overwrite", "--set", "scene.voxel_um=[0.5, 0.5]"]) == 0
    assert "records no voxel size" not in capsys.readouterr().err


def test_a_saturated_integer_frame_warns_with_its_share(tmp_path, rng, capsys):
    H = np.zeros((1, 3, 3, 5, 5), np.float32)
    H[..., 2, 2] = 1.0
    write_psf(tmp_path / "psf.npz", H, "H", depths_um=[0.0], metadata={"voxel_um": [0.5, 0.5]})
    img = rng.integers(10, 200, size=(9, 12)).astype(np.uint8)
    img[0, :3] = 255
    write_image(tmp_path / "img.tif", img)
    assert main(["run", str(_run_config(tmp_path, "psf.npz"))]) == 0
    err = capsys.readouterr().err
    assert "lfdeconv run: warning:" in err and "3 pixel(s) (2.78 % of the frame) are at 255" in err


def test_dark_and_saturation_checks_against_a_direct_count():
    from lfdeconv.raw.sensor import check_dark, check_saturation, dark_above_share, saturated_share

    frame = np.arange(100, dtype=np.float64).reshape(10, 10)
    assert dark_above_share(frame, 10.0) == 0.10  # 0..9 lie below
    dark = np.full((10, 10), 3.0)
    dark[9, 9] = 1000.0
    assert dark_above_share(frame, dark) == 0.04
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_dark(frame, 5.0, "d") == 0.05  # at the limit: no warning
        assert check_saturation(np.full((4, 4), 254, np.uint8), "f") == 0.0
        assert saturated_share(frame) == 0.0  # a float frame has no saturation value
    with pytest.warns(UserWarning, match=r"d is brighter than 6 % of the frame's pixels"):
        check_dark(frame, 6.0, "d")
    u16 = np.zeros((10, 10), np.uint16)
    u16[0, 0] = 65535
    with pytest.warns(UserWarning, match=r"1 pixel\(s\) \(1 % of the frame\) are at 65535"):
        assert check_saturation(u16, "f") == 0.01


def test_a_huge_simulated_psf_is_refused_at_once_naming_the_config_keys(tmp_path, capsys, monkeypatch):
    import time

    monkeypatch.setattr(resources, "available_memory", lambda: 4 << 30)
    cfg = tmp_path / "run.yaml"
    depths = ", ".join(f"{0.01 * i:.2f}" for i in range(3000))
    cfg.write_text(f"psf: {{simulate: {{optics: small, cache: false}}}}\nscene: {{depths_um: [{depths}]}}\n"
                   f"data: {{synthetic: {{phantom: beads}}}}\noutput: {{dir: {tmp_path / 'out'}}}\n")
    t0 = time.perf_counter()
    status = main(["run", str(cfg)])
    seconds = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert status == 2, err
    assert seconds < 5
    line = err.strip().splitlines()[-1]
    assert line.startswith("lfdeconv run: error: simulating the PSF (3000 depths")
    assert "4.00 GiB of memory is available" in line and "scene.depths_um" in line
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
