"""Compare an lfdeconv reconstruction of the vesicle data with napari-LF's own (examples/guv).

napari-LF reconstructs on 4 voxels per lenslet; lfdeconv on the rectified pixel grid
(``data.raw.pixels_per_lenslet`` voxels per lenslet). This script bins lfdeconv's volume to napari-LF's
lateral grid, puts the two stacks in one plane order, registers them laterally by the integer
shift that maximizes the correlation of their z-MIPs, and prints the Pearson correlation of every
plane pair. With ``--figure`` it draws MIPs and planes side by side.

The plane order comes from the volume's metadata: a volume written with ``output.z_order:
napari-lf`` is in napari-LF's order and is compared plane by plane as it is; one in lfdeconv's
order (the default) is compared with napari-LF's stack reversed (napari-LF's z runs opposite to
lfdeconv's). ``--as-stored`` compares plane ``i`` with plane ``i`` whatever the orders (a check).

    lfdeconv run configs/guv_experimental.yaml
    python scripts/compare_guv.py runs/guv_experimental/volume.tif --figure docs/guv_vs_napari.png
    lfdeconv run configs/guv_experimental.yaml --set output.z_order=napari-lf --set output.dir=runs/guv_napari_order
    python scripts/compare_guv.py runs/guv_napari_order/volume.tif      # the same figures, no reversal

Run time: a second or two; memory: a few MB.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lfdeconv.io import read_volume  # noqa: E402
from lfdeconv.reconstruct.metrics import match_grid, plane_correlations  # noqa: E402

NAPARI_VOXELS_PER_LENSLET = 4


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("volume", help="lfdeconv volume.tif of configs/guv_experimental.yaml")
    ap.add_argument("--reference", default=str(ROOT / "examples/guv/output_stack-10.tif"),
                    help="napari-LF's reconstruction (default: examples/guv/output_stack-10.tif)")
    ap.add_argument("--pixels-per-lenslet", type=int, default=None,
                    help="lfdeconv voxels per lenslet (default: from the volume's voxel size and the 100 µm pitch, 60x)")
    ap.add_argument("--figure", default=None, help="write a PNG comparing MIPs and planes")
    ap.add_argument("--as-stored", action="store_true",
                    help="compare plane i with plane i, without putting the stacks in one order")
    args = ap.parse_args(argv)

    ours, info = read_volume(args.volume)
    import tifffile

    ref = tifffile.imread(args.reference).astype(np.float64)
    z_order = info.metadata.get("z_order", "lfdeconv")
    reverse = z_order != "napari-lf" and not args.as_stored  # napari-LF's slices run opposite to lfdeconv's z
    if reverse:
        ref = ref[::-1]
    print(f"volume in {z_order!r} order; napari-LF's stack " + ("reversed" if reverse else "as stored"))
    depths = np.asarray(info.depths_um if getattr(info, "depths_um", None) is not None else np.arange(len(ours)))
    n = args.pixels_per_lenslet or int(round(100.0 / 60.0 / info.spacing_um[-1]))
    ours = ours.astype(np.float64)
    if n % NAPARI_VOXELS_PER_LENSLET:  # e.g. the default 3 voxels per lenslet: resample (linear) onto napari-LF's grid
        from scipy.ndimage import zoom

        factor = NAPARI_VOXELS_PER_LENSLET / n
        ours = zoom(ours, (1, factor, factor), order=1)
        print(f"lfdeconv's {n} voxels per lenslet resampled (linear) to napari-LF's {NAPARI_VOXELS_PER_LENSLET}")
        n = NAPARI_VOXELS_PER_LENSLET
        spacing = 100.0 / 60.0 / n
    else:
        spacing = info.spacing_um[-1]
    if len(ours) != len(ref):
        raise SystemExit(f"the volumes have {len(ours)} and {len(ref)} planes; reconstruct napari-LF's 10 planes")
    a, b, shift = match_grid(ours, ref, n // NAPARI_VOXELS_PER_LENSLET)
    corr = plane_correlations(a, b)
    mip = plane_correlations(a.max(axis=0)[None], b.max(axis=0)[None])[0]
    print(f"registered with a lateral shift of {shift} napari-LF voxels; overlap {a.shape[1]} x {a.shape[2]}")
    print("| z (µm) | " + " | ".join(f"{d:+.1f}" for d in depths) + " | z-MIP |")
    print("|---" * (len(depths) + 2) + "|")
    print("| correlation | " + " | ".join(f"{c:.3f}" for c in corr) + f" | {mip:.3f} |")
    print(f"mean plane correlation {np.mean(corr):.3f}")
    if args.figure:
        from lfdeconv.viz.figures import comparison_figure

        vox = spacing * (n // NAPARI_VOXELS_PER_LENSLET)
        comparison_figure(args.figure, a, b, depths_um=depths, voxel_um=vox, names=("lfdeconv", "napari-LF"),
                          correlations=corr, overwrite=True)
        print(f"wrote {args.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
