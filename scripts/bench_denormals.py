"""Do subnormal PSF values slow the projector? Time it with and without them, in one run.

A float32 PSF whose small tail values are 1e-42 (subnormal: below 1.2e-38) against the same PSF
with those values set to 0. ``LightFieldProjector`` flushes subnormal weights when it is built,
so the first two rows should match; the third row projects with the raw, unflushed weights to
show what the flush avoids.

    python scripts/bench_denormals.py
"""
from __future__ import annotations

import torch

from _benchutil import best_time

import lfdeconv
from lfdeconv.projector import functional as fn
from lfdeconv.reconstruct import RichardsonLucy


def main() -> None:
    gen = torch.Generator().manual_seed(0)
    H = torch.rand((5, 7, 7, 41, 41), generator=gen)
    tail = H < 0.3
    clean = torch.where(tail, torch.zeros_like(H), H)
    subnormal = torch.where(tail, torch.full_like(H, 1e-42), H)
    g = torch.rand((5, 140, 140), generator=gen)
    f = torch.poisson(lfdeconv.LightFieldProjector(clean)(g) * 50, generator=gen)
    rows = []
    for name, psf in (("zeros", clean), ("subnormals (flushed by the projector)", subnormal)):
        P = lfdeconv.LightFieldProjector(psf)
        rl = RichardsonLucy(P, max_iter=10)
        rows.append((name, best_time(lambda: rl(f), 2) / 10, best_time(lambda: P.forward_project(g), 3)))
    raw = fn.polyphase_weight(subnormal, depth_in_input=True)
    t_raw = best_time(lambda: fn.forward_project(g[None], raw, (7, 7), (41, 41)), 3)
    print("| PSF tail | s / RL iteration | s / forward projection |")
    print("|---|---|---|")
    for name, t_rl, t_proj in rows:
        print(f"| {name} | {t_rl:.4f} | {t_proj:.4f} |")
    print(f"| subnormals, raw weights (not flushed) | – | {t_raw:.4f} |")
    print(f"projection slowdown: flushed {rows[1][2] / rows[0][2]:.2f}×, unflushed {t_raw / rows[0][2]:.2f}×")


if __name__ == "__main__":
    main()
