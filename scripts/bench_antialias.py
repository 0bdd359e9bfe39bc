"""The anti-aliasing filter's cost against one forward projection, measured in the same run.

The filter is given its widest setting at every depth (the lenslet pitch, which it has only at
and near the native plane), so the ratio is an upper bound. Target: below 0.10 of a projection.

    python scripts/bench_antialias.py
"""
from __future__ import annotations

import torch

from _benchutil import best_time

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct.antialias import DepthLowPass

TARGET = 0.10
# (depths, pixels per lenslet N, voxels per lenslet s, kernel, image): the vesicle geometry on the
# rectified 8-pixel grid at s = 8 and s = 3, and the projector benchmark's geometry
CASES = [(10, 8, 8, 141, 224), (10, 8, 3, 141, 224), (7, 15, 15, 181, 330)]


def main() -> None:
    gen = torch.Generator().manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32; target: filter < {TARGET:g} × projection")
    print("| depths | N | s | kernel | image | filter taps | projection s | filter s | ratio | target met |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for nz, N, s, k, Y in CASES:
        P = LightFieldProjector(torch.rand((nz, s, s, k, k), generator=gen), lenslet_period=(N, N))
        g = torch.rand(P.volume_shape((Y, Y)), generator=gen)
        flt = DepthLowPass([s] * nz)  # the lenslet pitch in voxels: N / (N / s)
        with torch.no_grad():
            t_p = best_time(lambda: P.forward_project(g, image_shape=(Y, Y)), 3)
            t_f = best_time(lambda: flt(g), 5)
        ratio = t_f / t_p
        print(f"| {nz} | {N} | {s} | {k} | {Y} | {flt.kernel_y.shape[1]} | {t_p:.4f} | {t_f:.5f} | **{ratio:.3f}** | "
              f"{'yes' if ratio < TARGET else '**no**'} |")


if __name__ == "__main__":
    main()
