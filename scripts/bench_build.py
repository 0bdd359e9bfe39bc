"""Building a projector against a copy and the exact transpose of the same H, in one run.

    python scripts/bench_build.py            # 7 x 15 x 15 x 173 x 173 float32 (180 MB), best of 2-3

Prints the seconds of H.clone(), transpose_psf(H) and LightFieldProjector(H) (Hᵀ plus both polyphase
weights; weights="shared" keeps the forward weight only), and their ratios. About 15 s, 1.5 GB.
"""
import time

import torch

import lfdeconv

torch.manual_seed(0)
H = torch.rand(7, 15, 15, 173, 173)
def best(f, n=3):
    ts = []
    for _ in range(n):
        t = time.perf_counter(); f(); ts.append(time.perf_counter() - t)
    return min(ts)
t_clone = best(lambda: H.clone())
t_tr = best(lambda: lfdeconv.transpose_psf(H))
t_build = best(lambda: lfdeconv.LightFieldProjector(H), 2)
t_shared = best(lambda: lfdeconv.LightFieldProjector(H, weights="shared"), 2)
print(f"clone {t_clone:.3f} s, transpose {t_tr:.3f} s ({t_tr/t_clone:.1f}x clone), projector build {t_build:.2f} s "
      f"({t_build/t_tr:.1f}x transpose), shared {t_shared:.2f} s ({t_shared/t_tr:.1f}x transpose)")
