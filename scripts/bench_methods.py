"""Regularized Poisson methods and data-driven stopping against plain Richardson–Lucy, on phantoms with ground truth.

    nice -n 5 python scripts/bench_methods.py                 # shells and beads, the table in docs/guides/reconstruction.md
    python scripts/bench_methods.py --scenes beads --quick    # a fast look

For each phantom (:func:`lfdeconv.simulate.phantom.make_phantom`, imaged through a simulated light-field
PSF of the ``small`` preset with Poisson noise and a background) it runs every method and prints
Pearson's r against the truth (whole volume, and the native plane z = 0), the iterations, and the
time as a multiple of plain RL's 30 iterations measured just before it in the same run. The data are
rendered with the reconstruction's own model (the inverse crime): the figures compare the methods
with one another, not with real data (``scripts/bench_quality.py`` renders without it).
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct import RichardsonLucy
from lfdeconv.reconstruct.proximal import PoissonProximalGradient
from lfdeconv.reconstruct.rl_tv import RichardsonLucyTV
from lfdeconv.reconstruct.stopping import DiscrepancyStop, HoldoutStop
from lfdeconv.reconstruct.strength import discrepancy_strength
from lfdeconv.simulate import simulate_psf
from lfdeconv.simulate.phantom import make_phantom

DEPTHS = [-4.0, -2.0, 0.0, 2.0, 4.0]


def pearson(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(np.corrcoef(a.flatten().double().numpy(), b.flatten().double().numpy())[0, 1])


def methods(P: LightFieldProjector, iterations: int) -> dict:
    """name -> f(image) -> (volume, iterations)."""
    def rl(n, **kw):
        def run(f):
            m = RichardsonLucy(P, max_iter=n, **kw)
            return m(f), m.history.iterations
        return run

    def rltv(s):
        def run(f):
            m = RichardsonLucyTV(P, strength=s, max_iter=iterations)
            return m(f), m.history.iterations
        return run

    def pg(kind, s):
        def run(f):
            m = PoissonProximalGradient(P, penalty=kind, strength=s, max_iter=iterations)
            return m(f), m.history.iterations
        return run

    def pg_auto(kind):
        def run(f):
            def solve(s):
                v = PoissonProximalGradient(P, penalty=kind, strength=s, max_iter=iterations)(f)
                return v, P(v)
            choice, volume = discrepancy_strength(solve, f)
            return volume, f"{len(choice.runs)}×{iterations} (λ {choice.strength:.3g})"
        return run

    return {
        "RL, 30 iterations (default)": rl(30),
        f"RL, {iterations} iterations": rl(iterations),
        "RL + discrepancy stop": rl(3 * iterations, stop=DiscrepancyStop()),
        "RL + holdout stop (10 %)": rl(3 * iterations, stop=HoldoutStop(0.1, 5, 0)),
        "RL-TV, strength 0.003": rltv(0.003),
        "PG-TV, strength 0.01": pg("tv", 0.01),
        "PG-Hessian, strength 0.003": pg("hessian", 0.003),
        "PG-Hessian, strength auto": pg_auto("hessian"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["shells", "beads"])
    ap.add_argument("--iterations", type=int, default=60, help="iterations of the regularized methods")
    ap.add_argument("--photons", type=float, default=1000.0, help="peak of the phantom, photons per voxel")
    ap.add_argument("--quick", action="store_true", help="20 iterations, no auto strength")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: small element-wise operations on a "
                    "loaded machine are thousands of times slower with more threads than free cores)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    H = simulate_psf("small", DEPTHS, kernel_shape=(31, 31), dtype=torch.float32).H
    P = LightFieldProjector(H, background=2.0)
    iterations = 20 if args.quick else args.iterations
    table = methods(P, iterations)
    if args.quick:
        table.pop("PG-Hessian, strength auto")
    native = DEPTHS.index(0.0)
    print("| scene | method | Pearson r | r at z = 0 | iterations | time / RL 30 |")
    print("|---|---|---|---|---|---|")
    for scene in args.scenes:
        truth = torch.from_numpy(make_phantom(scene, (len(DEPTHS), 63, 63), 8, np.random.default_rng(0),
                                              z_scale_px=3.0)).float() * args.photons
        f = torch.poisson(P(truth), generator=torch.Generator().manual_seed(1))
        scores: list[float] = []
        RichardsonLucy(P, max_iter=3 * iterations)(f, callback=lambda k, v, s: scores.append(pearson(v, truth)) and False)
        best = int(np.argmax(scores))
        print(f"| {scene} | RL at its best iteration (oracle: needs the truth) | {scores[best]:.3f} | | {best + 1} | |")
        for name, run in table.items():
            t0 = time.perf_counter()
            RichardsonLucy(P, max_iter=30)(f)
            t_ref = time.perf_counter() - t0
            t0 = time.perf_counter()
            volume, n = run(f)
            seconds = time.perf_counter() - t0
            print(f"| {scene} | {name} | {pearson(volume, truth):.3f} | {pearson(volume[native], truth[native]):.3f} "
                  f"| {n} | {seconds / t_ref:.1f} |", flush=True)


if __name__ == "__main__":
    main()
