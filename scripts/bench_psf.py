"""Time the light-field PSF simulation against references of known cost, and against pyolaf's H.

7 depths from −150 to 150 µm of the 10x / NA 0.3 preset (15 × 15 classes) by default. Every time is
printed as a multiple of a float32 4096² matmul (and of a complex128 1024² FFT) timed in the same
process just before and after it, which is far more stable than bare seconds on a shared machine.
When pyolaf is importable (it is not a dependency: ``pip install --no-deps --target DIR pyolaf``
and ``PYTHONPATH=DIR``; it needs numpy, scipy, tqdm, tifffile, scikit-image, matplotlib, pyyaml),
its H for the same optics, depths and sensor sampling is timed in the same run (the native-plane
fields, the forward patterns and its clamp and normalisation; not its Ht), and the ratio printed.
pyolaf samples the field at the pixel pitch (one sample per pixel, aliased for this preset) and
clamps each pattern at 0.005 of its maximum.

    python scripts/bench_psf.py                       # the default (float32), float64, pyolaf
    python scripts/bench_psf.py --dtype float32 --repeats 3
    python scripts/bench_psf.py --oversampling 3 --threshold 1e-2 --no-pyolaf

Coarse voxel grids (``--grids GEOMETRY``): the simulation at ``s = N`` and at each ``s < N``
(``--voxels``), each with the NIP field's speed paths off ("before": the torch interpolation,
the Bessel matrices computed per field) and on ("after"), interleaved over ``--rounds`` rounds in
one process; times as multiples of a float32 matmul timed between the runs, the ratios
``s / N`` per path, and whether before and after give the same H bit for bit.

    python scripts/bench_psf.py --grids n11            # 11-px lenslets, s = 11, 5, 3
    python scripts/bench_psf.py --grids guv            # the vesicle's 8-px optics, s = 8, 4, 3
    python scripts/bench_psf.py --grids mouse --depth-count 3   # 40x / 0.9 air, 33 px, s = 33, 11, 5, 3
    python scripts/bench_psf.py --grids quick --quick  # seconds (tests/scripts/test_bench_psf.py)
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's lfdeconv, not an installed one

from lfdeconv.simulate import (  # noqa: E402
    OpticsParams, SimulatedPSF, load_optics, minimum_oversampling, required_oversampling, simulate_psf)
from lfdeconv.simulate import debye  # noqa: E402


def best_of(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def best_of_with_cpu(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(wall, process CPU) seconds of the fastest of ``repeats`` runs (CPU time sums the threads;
    on a shared machine it moves less than the wall time)."""
    best = (float("inf"), float("inf"))
    for _ in range(repeats):
        cpu, start = time.process_time(), time.perf_counter()
        fn()
        wall = time.perf_counter() - start
        if wall < best[0]:
            best = (wall, time.process_time() - cpu)
    return best


def reference_times() -> tuple[float, float]:
    """(float32 4096² matmul, complex128 1024² FFT), best of a few, in seconds."""
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(4096, 4096, generator=gen)
    b = torch.randn(4096, 4096, generator=gen)
    matmul = best_of(lambda: a @ b, 3)
    x = torch.randn(1024, 1024, dtype=torch.complex128, generator=gen)
    fft = best_of(lambda: torch.fft.fft2(x), 5)
    return matmul, fft


def pyolaf_h(optics: OpticsParams, depths: list[float]) -> Callable[[], object] | str:
    """A function that builds pyolaf's H for these optics, or the reason it cannot."""
    try:
        import yaml
        from pyolaf import lf
        from pyolaf.geometry import LFM_computeGeometryParameters, LFM_setCameraParams
    except ImportError:
        return "pyolaf not installed"
    if optics.grid != "square":
        return "pyolaf supports square lenslet grids only"
    steps = np.diff(depths)
    if len(depths) < 2 or not np.allclose(steps, steps[0]):
        return "pyolaf needs evenly spaced depths"
    n = optics.period[1]
    camera = dict(gridType="reg", focus="single", plenoptic=1, uLensMask=1, M=optics.magnification, NA=optics.na,
                  ftl=optics.tube_lens_f_um, lensPitch=optics.pitch_um, pixelPitch=optics.sensor_pixel_um,
                  fm=optics.f_microlens_um, mla2sensor=optics.sensor_distance_um, tube2mla=optics.tube_lens_f_um,
                  n=optics.immersion_index, WaveLength=optics.wavelength_um)
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as fh:
        yaml.safe_dump(camera, fh)
        path = fh.name

    def build() -> object:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()), \
                warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cam = LFM_setCameraParams(path, n)
            deepest = max(depths, key=abs) + cam["offsetFobj"]
            size = lf.LFM_computePSFsize(deepest, cam)
            side = int(2 * (size + 4) + 1) * n
            centres, res, _, _ = LFM_computeGeometryParameters(
                cam, np.array([]), [depths[0], depths[-1]], float(steps[0]), n, imgSize=[side, side])
            res["usedLensletCenters"] = lf.LFM_getUsedCenters(size, centres)
            half = int(max(res["Nnum"][1] * size, 2 * res["Nnum"][1]))
            res["yspace"] = res["sensorRes"][0] * np.arange(-half, half + 1)
            res["xspace"] = res["sensorRes"][1] * np.arange(-half, half + 1)
            res["yMLspace"] = res["sensorRes"][0] * np.arange(-res["Nnum_half"][0] + 1, res["Nnum_half"][0])
            res["xMLspace"] = res["sensorRes"][1] * np.arange(-res["Nnum_half"][1] + 1, res["Nnum_half"][1])
            stack = lf.LFM_calcPSFAllDepths(cam, res)
            mla = lf.LFM_mlaTransmittance(cam, res, lf.LFM_ulensTransmittance(cam, res))
            H = lf.LFM_computeForwardPatternsWaves(stack, mla, cam, res)
            return lf.ignoreSmallVals(H, 0.005), 2 * half + 1

    return build


def grid_geometry(name: str, depth_count: int | None) -> tuple[str, OpticsParams, list[float], dict, list[int]]:
    """(description, optics, depths, simulate_psf options, default coarse s) of a ``--grids`` geometry."""
    if name == "quick":
        optics, depths, options, voxels = load_optics("small"), [0.0, 3.0], dict(kernel_shape=(21, 21)), [3]
        text = "small preset (7-px lenslets), 2 depths, 21² kernels"
    elif name == "n11":
        optics = load_optics("small").replace(pixel_um=45.5 / 11)
        depths, options, voxels = [-6.0, -3.0, 0.0, 3.0, 6.0], {}, [5, 3]
        text = "small preset on 11-px lenslets (pixel 45.5/11 µm), 5 depths -6…6 µm, threshold 1e-3"
    elif name == "guv":
        from lfdeconv.raw.sensor import rectified_optics

        optics = rectified_optics(ROOT / "configs" / "optics" / "guv_60x_na12.yaml", 8)
        depths, options, voxels = [-4.5 + k for k in range(10)], {}, [4, 3]
        text = "the vesicle's 60x / 1.2 optics rectified to 8-px lenslets, its 10 depths, threshold 1e-3"
    elif name == "mouse":
        # 40x / 0.9 air, 214.5 µm f-number-matched lenslets of 33 px of 6.5 µm, GFP emission.
        optics = OpticsParams(magnification=40.0, na=0.9, wavelength_um=0.525, pitch_um=214.5,
                              f_microlens_um=4766.0, pixel_um=6.5)
        depths, options, voxels = [float(z) for z in np.linspace(-12.6, 12.6, 15)], dict(kernel_shape=(301, 301)), [11, 5, 3]
        text = "40x / 0.9 air, 33-px lenslets, depths -12.6…12.6 µm, 301² kernels"
    else:
        raise SystemExit(f"--grids: unknown geometry {name!r}; choose quick, n11, guv or mouse")
    if depth_count is not None and depth_count < len(depths):
        depths = [depths[round(i * (len(depths) - 1) / max(1, depth_count - 1))] for i in range(depth_count)]
        text += f" (of them {depth_count} depths: {', '.join(f'{z:g}' for z in depths)})"
    return text, optics, depths, options, voxels


def set_speed_paths(on: bool) -> None:
    """The NIP field's compiled interpolation and Bessel-matrix reuse on ("after") or off ("before")."""
    debye.COMPILED_HERMITE = on
    debye.REUSE_BESSEL = on


def time_grids(args: argparse.Namespace) -> None:
    """``--grids``: s = N against each s < N, before and after, interleaved; ratios to a matmul of the same run."""
    from _benchutil import MatmulReference

    text, optics, depths, options, default_voxels = grid_geometry(args.grids, args.depth_count)
    voxels = [None] + [int(v) for v in (args.voxels or default_voxels)]
    n = optics.period[1]
    reference = MatmulReference(512 if args.quick else 2048)
    print(f"{text}: period {optics.period}; torch threads {torch.get_num_threads()}; {args.rounds} round(s), "
          f"best of each; times in float32 {reference.n}² matmuls timed between the runs")
    for path in (False, True):  # warm-up (first calls, the compiled loop)
        set_speed_paths(path)
        simulate_psf(optics, depths[:1], voxels_per_lenslet=voxels[-1], **options)
    best: dict[tuple, tuple[float, float]] = {}
    results: dict[tuple, SimulatedPSF] = {}
    for _ in range(args.rounds):
        for s in voxels:
            for path in ("before", "after"):
                set_speed_paths(path == "after")
                cpu, start = time.process_time(), time.perf_counter()
                psf = simulate_psf(optics, depths, voxels_per_lenslet=s, **options)
                wall, cpu = time.perf_counter() - start, time.process_time() - cpu
                per = reference.n ** 3 / reference.rate()  # one matmul right after each run
                old = best.get((s, path), (float("inf"), float("inf")))
                best[(s, path)] = (min(old[0], wall / per), min(old[1], cpu / per))
                results[(s, path)] = psf
    set_speed_paths(True)
    print("| s | classes computed (of s²) | H | before: wall / CPU (matmuls) | after: wall / CPU (matmuls) "
          "| after / before (wall / CPU) | s / N before (wall / CPU) | s / N after (wall / CPU) | H before = after |")
    print("|---|---|---|---|---|---|---|---|---|")

    def ratio(x: tuple[float, float], y: tuple[float, float]) -> str:
        return f"{x[0] / y[0]:.2f} / {x[1] / y[1]:.2f}"

    for s in voxels:
        b, a = best[(s, "before")], best[(s, "after")]
        psf = results[(s, "after")]
        same = torch.equal(results[(s, "before")].H, psf.H)
        label = f"{n} (= N)" if s is None else str(s)
        print(f"| {label} | {psf.computed_classes} of {psf.H.shape[1] * psf.H.shape[2]} | {tuple(psf.H.shape)} "
              f"| {b[0]:.2f} / {b[1]:.2f} | {a[0]:.2f} / {a[1]:.2f} | {ratio(a, b)} "
              f"| {ratio(b, best[(None, 'before')])} | {ratio(a, best[(None, 'after')])} "
              f"| {'bit for bit' if same else 'DIFFERENT'} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="lfm_10x_na03")
    parser.add_argument("--depths", type=float, nargs="*", default=[-150.0, -100.0, -50.0, 0.0, 50.0, 100.0, 150.0])
    parser.add_argument("--oversampling", type=int, nargs="*", default=None,
                        help="samples per pixel to time (default: the default sampling only)")
    parser.add_argument("--dtype", choices=["float32", "float64"], nargs="*", default=["float32", "float64"],
                        help="precisions to time (float32 is the default)")
    parser.add_argument("--threshold", type=float, default=1e-3, help="support threshold")
    parser.add_argument("--repeats", type=int, default=1, help="best of this many runs per case")
    parser.add_argument("--no-pyolaf", action="store_true", help="skip pyolaf even when it is installed")
    parser.add_argument("--grids", metavar="GEOMETRY", help="time s = N against s < N: quick, n11, guv or mouse")
    parser.add_argument("--voxels", type=int, nargs="*", help="--grids: the coarse s to time (default per geometry)")
    parser.add_argument("--rounds", type=int, default=2, help="--grids: interleaved rounds (best of them)")
    parser.add_argument("--depth-count", type=int, help="--grids: only this many of the geometry's depths, evenly spread")
    parser.add_argument("--quick", action="store_true", help="--grids: one round and a 512² matmul (seconds)")
    parser.add_argument("--threads", type=int, help="torch (and compiled-loop) threads; default torch's")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.grids:
        if args.quick:
            args.rounds = 1
        time_grids(args)
        return
    optics = load_optics(args.preset)
    depths = list(args.depths)
    qs = args.oversampling or [required_oversampling(optics)]
    print(f"preset {args.preset}: period {optics.period}, {len(depths)} depths {depths[0]}..{depths[-1]} µm, "
          f"torch threads {torch.get_num_threads()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")
    print(f"oversampling: minimum unaliased {minimum_oversampling(optics)}, default {required_oversampling(optics)}")
    matmul0, fft0 = reference_times()
    print(f"reference: float32 4096² matmul {matmul0:.3f} s ({2 * 4096 ** 3 / matmul0 / 1e9:.1f} GFLOP/s), "
          f"complex128 1024² FFT {fft0 * 1e3:.1f} ms")
    ours: dict[str, float] = {}
    psf = None
    for q in qs:
        for name in args.dtype:
            dtype = getattr(torch, name)
            holder = {}
            elapsed, cpu = best_of_with_cpu(lambda: holder.update(psf=simulate_psf(
                optics, depths, oversampling=q, dtype=dtype, support_threshold=args.threshold)), args.repeats)
            psf = holder["psf"]
            matmul1, fft1 = reference_times()
            in_matmuls = elapsed / ((matmul0 + matmul1) / 2)
            ours[f"q={q} {name}"] = in_matmuls
            print(f"q={q} {name} threshold {args.threshold:g}: {elapsed:.2f} s (CPU {cpu:.2f} s) = {in_matmuls:.2f} matmuls = "
                  f"{elapsed / ((fft0 + fft1) / 2):.0f} FFTs; H {tuple(psf.H.shape)}, {psf.computed_classes} classes "
                  f"computed, reference drift {matmul1 / matmul0:.2f}×")
            matmul0, fft0 = matmul1, fft1
    build = None if args.no_pyolaf else pyolaf_h(optics, depths)
    if build is None:
        print("pyolaf: skipped (--no-pyolaf)")
    elif isinstance(build, str):
        print(f"pyolaf: {build}; its H time is not measured here")
    else:
        holder = {}
        elapsed, cpu = best_of_with_cpu(lambda: holder.update(out=build()), args.repeats)
        matmul1, _ = reference_times()
        in_matmuls = elapsed / ((matmul0 + matmul1) / 2)
        H, side = holder["out"]
        print(f"pyolaf H: {elapsed:.2f} s (CPU {cpu:.2f} s) = {in_matmuls:.2f} matmuls; {H.shape[0]}×{H.shape[1]} classes × "
              f"{H.shape[2]} depths of {side}² px at one sample per pixel (aliased), clamped at 0.005; reference "
              f"drift {matmul1 / matmul0:.2f}×")
        for case, value in ours.items():
            print(f"  lfdeconv {case} / pyolaf = {value / in_matmuls:.2f}")
    if psf is not None:
        print(psf.summary())


if __name__ == "__main__":
    main()
