"""scripts/compare_guv.py: a volume on 3 voxels per lenslet (the default grid) is resampled onto napari-LF's 4."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import tifffile

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = ROOT / "examples" / "guv" / "output_stack-10.tif"


def _script():
    spec = importlib.util.spec_from_file_location("_compare_guv", ROOT / "scripts" / "compare_guv.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_coarse_volume_is_resampled_onto_napari_lf_grid_and_agrees_with_its_own_source(tmp_path, capsys):
    from scipy.ndimage import zoom

    from lfdeconv.io import write_volume

    ref = tifffile.imread(REFERENCE).astype(np.float64)[::-1]  # into lfdeconv's z order
    coarse = zoom(ref, (1, 3 / 4, 3 / 4), order=1)  # napari-LF's stack on 3 voxels per 100/60 µm lenslet
    depths = np.arange(-4.5, 5.0, 1.0)
    write_volume(tmp_path / "v.tif", coarse.astype(np.float32), voxel_um=(1.0, 100 / 60 / 3, 100 / 60 / 3),
                 depths_um=depths)
    assert _script().main([str(tmp_path / "v.tif")]) in (0, None)
    out = capsys.readouterr().out
    assert "3 voxels per lenslet resampled (linear) to napari-LF's 4" in out
    mean = float(out.split("mean plane correlation")[1].split()[0])
    assert mean > 0.9  # its own stack, down- and up-sampled: near 1, where an unregistered grid gives far less
