"""Do denormal PSF values slow Richardson–Lucy? Time RL with and without them in one run.

A float32 PSF whose small tail values are set to 1e-42 (denormal: below 1.2e-38) against the same
PSF with those values set to 0. RL flushes denormals on the CPU during its iterations, so the
ratio should be near 1; the script also times a bare projection with flushing off, to show what
the flush avoids.

    python scripts/bench_denormals.py
"""
from __future__ import annotations

import torch

from _benchutil import best_time

import lfdeconv
from lfdeconv.reconstruct import RichardsonLucy


def main() -> None:
    gen = torch.Generator().manual_seed(0)
    H = torch.rand((5, 7, 7, 41, 41), generator=gen)
    tail = H < 0.3
    clean = torch.where(tail, torch.zeros_like(H), H)
    denormal = torch.where(tail, torch.full_like(H, 1e-42), H)
    f = torch.poisson(lfdeconv.LightFieldProjector(clean)(torch.rand((5, 140, 140), generator=gen)) * 50, generator=gen)
    rows = []
    for name, psf in (("zeros", clean), ("denormals", denormal)):
        P = lfdeconv.LightFieldProjector(psf)
        rl = RichardsonLucy(P, max_iter=10)
        t_rl = best_time(lambda: rl(f), 2) / 10
        g = torch.rand((5, 140, 140), generator=gen) * 1e-30
        t_proj = best_time(lambda: P.project(g), 3)
        rows.append((name, t_rl, t_proj))
    print("| PSF tail | s / RL iteration (flush on) | s / projection of a tiny volume (flush off) |")
    print("|---|---|---|")
    for name, t_rl, t_proj in rows:
        print(f"| {name} | {t_rl:.4f} | {t_proj:.4f} |")
    print(f"RL slowdown from denormals: {rows[1][1] / rows[0][1]:.2f}×; bare projection: {rows[1][2] / rows[0][2]:.2f}×")


if __name__ == "__main__":
    main()
