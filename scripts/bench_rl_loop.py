"""Projections alone against the same projections inside Richardson–Lucy, per iteration, in one run.

    python scripts/bench_rl_loop.py                        # vesicle at s = 3 and the demo at s = 3 and 7
    python scripts/bench_rl_loop.py --psf runs/guv/psf.npz # the vesicle's own PSF (n_z, 8, 8, n_t, n_s)
    python scripts/bench_rl_loop.py --against /tmp/old     # interleaved with another lfdeconv tree
    python scripts/bench_rl_loop.py --quick                # small PSFs, seconds (tests/scripts runs it)

Cases (``name: n_z, pixels per lenslet N, voxels per lenslet s, kernel, image``):

* ``vesicle s=3``: 10 depths, N = 8, s = 3, 141² kernels, a 224² image (issue 18's figure). With
  ``--psf`` the classes at the voxel anchors of a one-voxel-per-pixel PSF (e.g. the ``psf.npz`` that
  ``lfdeconv run configs/guv_experimental.yaml --set psf.save=psf.npz`` writes); without, a random
  PSF whose depths reach ``20 + 6·|k|`` px from the centre (the depth plan then sorts and skips).
* ``demo s=3`` / ``demo s=7``: the demo's geometry (5 depths, N = 7, 61² kernels, 63² image), the
  same random support rule; their per-iteration ratio against the multiply–adds' ratio shows the
  fixed per-iteration costs.

For each case, interleaved and best of ``--repeats`` rounds: ``forward_project`` alone and
``back_project`` alone (best of 5 calls each, under ``torch.no_grad`` as RL runs), and an RL
iteration (the best of 10 from ``history.seconds``, like the best call alone; the mean in brackets:
on a busy machine the mean holds the time the process waited for a core). ``RL's own`` is the
iteration less forward and back alone, and ``in RL / alone`` the iteration over forward + back
alone. Inside RL each projection call is timed too (best call, ``alone / in RL``). ``--against DIR`` measures another checkout in child processes alternately with
this one (``--rounds`` each): before and after in one run.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

# name: (n_z, N, s, kernel, image)
CASES = {"vesicle s=3": (10, 8, 3, 141, 224), "demo s=3": (5, 7, 3, 61, 63), "demo s=7": (5, 7, 7, 61, 63)}
QUICK = {"small s=2": (3, 5, 2, 21, 40), "small s=5": (3, 5, 5, 21, 40)}


def _anchors(N: int, s: int) -> list[int]:
    from lfdeconv.core.voxel_grid import voxel_grid

    return [int(a) for a in voxel_grid((N, N), (s, s)).y.voxel_anchors()]


def _psf(case: tuple[int, ...], psf_file: Path | None) -> torch.Tensor:
    """``(n_z, s, s, k, k)`` float32: the file's classes at the voxel anchors, or a random PSF of growing support."""
    n_z, N, s, k, _ = case
    a = _anchors(N, s)
    if psf_file is not None:
        H = np.load(psf_file)
        H = H["H"] if hasattr(H, "files") else H
        return torch.from_numpy(np.ascontiguousarray(H[:, a][:, :, a], dtype=np.float32))
    gen = torch.Generator().manual_seed(0)
    H = torch.rand((n_z, s, s, k, k), generator=gen)
    r = torch.arange(k) - k // 2
    dist = torch.sqrt(r.view(-1, 1).double() ** 2 + r.view(1, -1).double() ** 2)
    for z in range(n_z):
        H[z] *= (dist <= 20 + 6 * abs(z - n_z // 2)).to(H.dtype)
    return H


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


@contextlib.contextmanager
def _timed_calls(P):
    """Record the seconds of each ``forward_project`` / ``back_project`` call of ``P`` (instance wrappers)."""
    calls: dict[str, list[float]] = {"forward_project": [], "back_project": []}

    def timed(name):
        method = getattr(P, name)

        def call(*args, **kwargs):
            t0 = time.perf_counter()
            out = method(*args, **kwargs)
            calls[name].append(time.perf_counter() - t0)
            return out
        return call

    for name in calls:
        setattr(P, name, timed(name))
    try:
        yield calls
    finally:
        for name in calls:
            delattr(P, name)


def measure(cases: dict, psf_file: Path | None, repeats: int, iterations: int) -> dict:
    """Per case: forward and back alone and an RL iteration, seconds (best of ``repeats``, interleaved)."""
    import lfdeconv
    from lfdeconv.reconstruct import RichardsonLucy

    setups = {}
    for name, case in cases.items():
        n_z, N, s, k, Y = case
        use_file = psf_file if name.startswith("vesicle") else None
        P = lfdeconv.LightFieldProjector(_psf(case, use_file), lenslet_period=(N, N))
        gen = torch.Generator().manual_seed(1)
        with torch.no_grad():
            image = P.forward_project(torch.rand(P.volume_shape((Y, Y)), generator=gen), (Y, Y)) + 0.1
        volume = torch.rand(P.volume_shape((Y, Y)), generator=gen)
        setups[name] = (P, image, volume, RichardsonLucy(P, max_iter=iterations))
    times = {name: {k: [] for k in ("forward", "back", "forward_in_rl", "back_in_rl", "rl", "rl_mean")} for name in cases}
    for _ in range(repeats + 1):  # the first round warms up (numba kernels, caches)
        for name, (P, image, volume, rl) in setups.items():
            Y = image.shape[-1]
            with torch.no_grad():
                times[name]["forward"].append(_best(lambda: P.forward_project(volume, (Y, Y)), 5))
                times[name]["back"].append(_best(lambda: P.back_project(image), 5))
            with _timed_calls(P) as inside:
                seconds = rl.reconstruct(image).history.seconds
            times[name]["forward_in_rl"].append(min(inside["forward_project"]))
            times[name]["back_in_rl"].append(min(inside["back_project"]))
            times[name]["rl"].append(float(np.diff(seconds).min()))  # the best iteration, as the best call alone
            times[name]["rl_mean"].append((seconds[-1] - seconds[0]) / (len(seconds) - 1))
    out = {"tree": str(Path(lfdeconv.__file__).parents[1]), "threads": torch.get_num_threads(), "cases": {}}
    for name, t in times.items():
        P = setups[name][0]
        macs = P.plan.forward.macs_per_column() * (setups[name][1].shape[-1] // P.period[0]) ** 2
        out["cases"][name] = {k: min(v[1:]) for k, v in t.items()} | {"macs": macs}
    return out


def _rows(label: str, m: dict) -> list[str]:
    rows = []
    for name, c in m["cases"].items():
        alone = c["forward"] + c["back"]
        rows.append(f"| {label} | {name} | {1e3 * c['forward']:.2f} / {1e3 * c['forward_in_rl']:.2f} | "
                    f"{1e3 * c['back']:.2f} / {1e3 * c['back_in_rl']:.2f} | {1e3 * c['rl']:.2f} ({1e3 * c['rl_mean']:.2f}) | "
                    f"{1e3 * (c['rl'] - alone):.2f} | {c['rl'] / alone:.2f} |")
    pairs = [(a, b) for a, b in (("demo s=3", "demo s=7"), ("small s=2", "small s=5")) if a in m["cases"]]
    for a, b in pairs:
        ca, cb = m["cases"][a], m["cases"][b]
        rows.append(f"| {label} | {b} / {a} | | | {cb['rl'] / ca['rl']:.2f} (MACs {cb['macs'] / ca['macs']:.2f}) | | |")
    return rows


HEADER = ("| tree | case | forward ms, alone / in RL | back ms, alone / in RL | RL iteration ms, best (mean) | RL's own ms | "
          "in RL / alone |\n|---|---|---|---|---|---|---|")


def _child(tree: Path, args: argparse.Namespace) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--repeats", str(args.repeats),
           "--threads", str(torch.get_num_threads())] + (["--quick"] if args.quick else []) + (
           ["--psf", str(args.psf.resolve())] if args.psf else [])
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=str(tree), check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--psf", type=Path, default=None, help="a one-voxel-per-pixel PSF (.npz with H, or .npy) for the vesicle")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="small PSFs and one repeat: seconds")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own count)")
    p.add_argument("--against", type=Path, default=None, help="another lfdeconv tree, measured interleaved")
    p.add_argument("--rounds", type=int, default=2, help="with --against: child processes per tree, alternating")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cases = QUICK if args.quick else CASES
    repeats = 1 if args.quick else args.repeats
    if args.child:
        print(json.dumps(measure(cases, args.psf, repeats, 4 if args.quick else 10)))
        return
    print(f"{torch.get_num_threads()} threads, best of {repeats}; PSF: {args.psf or 'random, growing support'}\n")
    print(HEADER)
    if args.against is None:
        print("\n".join(_rows("this tree", measure(cases, args.psf, repeats, 4 if args.quick else 10))))
        return
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    for _ in range(args.rounds):
        runs["before"].append(_child(args.against.resolve(), args))
        runs["after"].append(_child(ROOT, args))
    for label, results in runs.items():
        best = {"cases": {name: {k: min(r["cases"][name][k] for r in results) for k in results[0]["cases"][name]}
                          for name in results[0]["cases"]}}
        print("\n".join(_rows(label, best)))


if __name__ == "__main__":
    main()
