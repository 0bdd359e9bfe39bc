"""Torch threads on a loaded machine: a projection with 1, 2 and 4 threads against artificial load.

Run from the repository root (about 2 minutes on this project's 2-core machine)::

    python scripts/bench_threads.py [--threads 1 2 4 2p] [--repeats 3] [--rounds 3] [--back] [--geometry demo]

Each thread count runs in its own process, which sets its torch threads once at start (as a run
or a Dask worker does) and builds the projector of the 15-pixel benchmark geometry on a coarser
grid: 7 depths, 5 x 5 voxels per lenslet, 181² kernels, a 495² image (volume (7, 165, 165);
``--geometry demo``: the demo's 5 x 7 x 7 x 41² PSF on a 63² image). The parent then loads the
machine in turn with nothing, 1 and 2 busy-loop processes (``while True: pass``) and one other
torch process doing 4096² matmuls on its default threads, and asks every child for ``--repeats``
forward projections (``--back``: back projections too) under each load; ``--rounds`` sweeps
over the loads interleave them. ``2p``: 2 threads with ``OMP_WAIT_POLICY=PASSIVE``.

The table gives the median time of a projection as a ratio to the median of the first thread
count (1) on the idle machine, both measured in this run, and the worst of the repeats the same
way. Under each load it also prints what a run would see when it chooses ``threads: auto``
(:func:`lfdeconv.core.resources.usable_cores`): the 1-minute load average (which includes this
benchmark's own earlier timings), the CPUs busy now, and the cores it would use.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

_LOADS = {
    "idle": [],
    "1 busy loop": [[sys.executable, "-c", "while True: pass"]],
    "2 busy loops": [[sys.executable, "-c", "while True: pass"]] * 2,
    "torch matmul process": [[sys.executable, "-c",
                              "import torch\na = torch.randn(4096, 4096)\nwhile True: a @ a"]],
}


def _child(threads: int, geometry: str, back: bool) -> None:
    """Set the torch threads once, build the projector, then time projections on each ``go`` line of stdin."""
    import torch

    torch.set_num_threads(threads)
    import lfdeconv

    gen = torch.Generator().manual_seed(0)
    if geometry == "demo":
        H, period, image = torch.rand((5, 7, 7, 41, 41), generator=gen), 7, (63, 63)
    else:
        H, period, image = torch.rand((7, 5, 5, 181, 181), generator=gen), 15, (495, 495)
    P = lfdeconv.LightFieldProjector(H, lenslet_period=(period, period))
    g = torch.rand(P.volume_shape(image), generator=gen)
    f = torch.rand(image, generator=gen)
    ops = [("forward", lambda: P.forward_project(g, image_shape=image))]
    if back:
        ops.append(("back", lambda: P.back_project(f)))
    with torch.no_grad():
        for _, op in ops:
            op()  # warm up
        print("ready", flush=True)
        for line in sys.stdin:
            repeats = int(line)
            out = []
            for name, op in ops:
                times = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    op()
                    times.append(time.perf_counter() - t0)
                out.append(name + ":" + ",".join(f"{t:.6f}" for t in times))
            print(" ".join(out), flush=True)


def _label(n: str) -> str:
    k = n.rstrip("p")
    return f"{k} thread{'s' * (k != '1')}" + (", passive wait" if n.endswith("p") else "")


def _what_auto_sees() -> str:
    """The 1-minute load average, the CPUs busy now and the cores ``threads: auto`` would use, under this load."""
    from lfdeconv.core.resources import available_cores, busy_cpus_now, usable_cores

    load, busy = os.getloadavg()[0], busy_cpus_now()
    cores = available_cores({})
    return f"{load:.2f}, {busy:.1f} → {usable_cores(cores, load=load, busy=busy).count}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", nargs="+", default=["1", "2", "4", "2p"],
                    help="torch threads of each process; a trailing p sets OMP_WAIT_POLICY=PASSIVE there")
    ap.add_argument("--repeats", type=int, default=3, help="projections per cell and round")
    ap.add_argument("--rounds", type=int, default=3, help="sweeps over the loads, one after the other")
    ap.add_argument("--settle", type=float, default=2.0, help="seconds a load runs before the timing starts")
    ap.add_argument("--geometry", choices=["coarse", "demo"], default="coarse")
    ap.add_argument("--back", action="store_true", help="time back projections too")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        _child(int(args.child.rstrip("p")), args.geometry, args.back)
        return
    import torch

    here = os.path.dirname(os.path.abspath(__file__))
    children = {}
    for n in args.threads:
        env = {**os.environ, **{k: n.rstrip("p") for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                                            "OPENBLAS_NUM_THREADS")}}
        env.pop("OMP_WAIT_POLICY", None)
        if n.endswith("p"):
            env["OMP_WAIT_POLICY"] = "PASSIVE"
        cmd = [sys.executable, os.path.join(here, "bench_threads.py"), "--child", n, "--geometry", args.geometry]
        children[n] = subprocess.Popen(cmd + (["--back"] if args.back else []), stdin=subprocess.PIPE,
                                       stdout=subprocess.PIPE, text=True, env=env)
    for n, p in children.items():
        if p.stdout.readline().strip() != "ready":
            raise SystemExit(f"the {n}-thread process did not start")
    results: dict[tuple[str, str], dict[str, list[float]]] = {}
    seen: dict[str, str] = {}
    try:
        for _ in range(args.rounds):  # rounds interleave the loads, so that a change in the machine's
            for load, cmds in _LOADS.items():  # other work spreads over all of them
                procs = [subprocess.Popen(c, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for c in cmds]
                try:
                    time.sleep(args.settle if procs else 0.5)
                    seen.setdefault(load, _what_auto_sees())  # before the first timing, as a run would
                    for n, p in children.items():
                        p.stdin.write(f"{args.repeats}\n")
                        p.stdin.flush()
                        for part in p.stdout.readline().split():
                            op, times = part.split(":")
                            results.setdefault((load, n), {}).setdefault(op, []).extend(
                                float(t) for t in times.split(","))
                finally:
                    for q in procs:
                        q.kill()
                        q.wait()
    finally:
        for p in children.values():
            p.stdin.close()
            p.wait()
    ops = list(next(iter(results.values())))
    print(f"torch {torch.__version__}, {len(os.sched_getaffinity(0))} cores available, {os.cpu_count()} online; "
          f"geometry {args.geometry}; median and worst of {args.rounds} x {args.repeats} projections per cell, as ratios to the "
          f"median of {_label(args.threads[0])} on the idle machine (this run)")
    for op in ops:
        base = statistics.median(results["idle", args.threads[0]][op])
        print(f"\n{op} projection, 1 thread idle: {base * 1e3:.1f} ms (median)\n")
        print("| load | load avg, CPUs busy now → auto cores | " + " | ".join(_label(n) for n in args.threads) + " |")
        print("|---|---|" + "---|" * len(args.threads))
        for load in _LOADS:
            cells = []
            for n in args.threads:
                t = results[load, n][op]
                cells.append(f"{statistics.median(t) / base:.2f} (worst {max(t) / base:.2f})")
            print(f"| {load} | {seen[load]} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
