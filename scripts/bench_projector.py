"""Benchmark the polyphase conv2d projector against a float32 matmul timed in the same run.

Geometry (docs/theory.md#the-polyphase-projector): 7 depths, 15 × 15 classes, 181 × 181 kernels, a 495 × 495 image, random
PSF values. Reports seconds, effective GMAC/s (``n_voxels · n_t · n_s`` multiply–accumulates per
projection, the operation count of the definition) and that rate as a fraction of the matmul
rate. Also checks on a crop that the float32 projection agrees with float64.

    python scripts/bench_projector.py
    python scripts/bench_projector.py --image 330 --repeats 2
    python scripts/bench_projector.py --voxels 15 5 3 1     # coarser voxel grids, same run

With ``--voxels`` the volume has ``s`` voxels per 15-pixel lenslet per axis; the effective MACs
are then ``n_voxels · n_t · n_s`` with the coarser voxel count.

    python scripts/bench_projector.py --table --repeats 1
    python scripts/bench_projector.py --psf /tmp/H.npy --image 224

``--table``: periods 5, 8, 11, 15, 19 × images of 10, 20, 40, 60 lenslets × forward / back, 7 depths,
kernel ``k = 2·round(6·n) + 1`` (about 12 lenslets across, 13 × 13 taps), random dense PSF; each
cell is the effective MAC rate as a fraction of the same-run 4096² matmul, for the per-tap GEMMs of
before (``strategy="tap"``; the back weight as a contiguous copy, the layout it had) and for the
automatic choice now (``strategy="auto"``), and for the FFT strategy (:mod:`lfdeconv.projector.fft`, its
spectra built before the timing; a cell whose spectra exceed ``--fft-max-gb`` shows "–"). The FFT rate
counts the same effective MACs, so it can exceed 1. ``--periods`` / ``--lenslets`` narrow it.

``--psf``: a PSF saved with ``numpy.save`` (e.g. a simulated one with per-depth kernel sizes): MACs
executed with the per-depth support plan against the padded count (every depth at the largest
kernel) and the effective counts, and the time with and without skipping, in one run.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from _benchutil import MatmulReference, best_time, interleaved_best, matmul_rate

import lfdeconv
from lfdeconv.projector import fft as fft_path
from lfdeconv.projector import functional as fn

TARGET_FRACTION = 0.60  # effective MAC rate ≥ 60 % of a float32 matmul in the same run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nz", type=int, default=7)
    p.add_argument("--period", type=int, default=15)
    p.add_argument("--kernel", type=int, default=181)
    p.add_argument("--image", type=int, default=495)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--voxels", type=int, nargs="+", default=None,
                   help="voxels per lenslet s to measure (default: the period, one voxel per pixel)")
    p.add_argument("--table", action="store_true", help="period × image × direction table (before / after)")
    p.add_argument("--periods", type=int, nargs="+", default=[5, 8, 11, 15, 19])
    p.add_argument("--lenslets", type=int, nargs="+", default=[10, 20, 40, 60])
    p.add_argument("--fft-max-gb", type=float, default=2.0, help="--table: skip the FFT cell where its spectra exceed this")
    p.add_argument("--psf", default=None, help="a .npy PSF (n_z, n, n, n_t, n_s): per-depth support MACs and times")
    p.add_argument("--replot", default=None, metavar="TABLE",
                   help="draw the figure of a saved --table output (the printed text) instead of measuring")
    p.add_argument("--figure", default="projector_table.png", help="where --replot writes its figure")
    args = p.parse_args()
    if args.replot:
        return replot(args.replot, args.figure)
    if args.table:
        return table(args)
    if args.psf:
        return psf_support(args)
    gen = torch.Generator().manual_seed(0)
    voxels = args.voxels or [args.period]
    rate_mm = matmul_rate()
    rows = []
    for s in voxels:
        shape = (args.nz, s, s, args.kernel, args.kernel)
        H = torch.rand(shape, generator=gen)
        t0 = time.perf_counter()
        P = lfdeconv.LightFieldProjector(H, lenslet_period=(args.period, args.period))
        t_build = time.perf_counter() - t0
        vol_shape = P.volume_shape((args.image, args.image))
        g = torch.rand(vol_shape, generator=gen)
        f = torch.rand((args.image, args.image), generator=gen)
        image = (args.image, args.image)
        with torch.no_grad():
            t_fwd = best_time(lambda: P.forward_project(g, image_shape=image), args.repeats)
            t_back = best_time(lambda: P.back_project(f), args.repeats)
            t_fft = (None, None)
            geometry = fft_path.fft_geometry(P.grid, P.shape.kernel, image, args.nz)
            if fft_path.spectra_nbytes(geometry, 4) <= args.fft_max_gb * 1e9:
                spectra = fft_path.psf_spectra(P.H, P.grid, image)
                t_fft = (best_time(lambda: fft_path.forward_project_fft(g[None], spectra, geometry), args.repeats),
                         best_time(lambda: fft_path.back_project_fft(f[None], spectra, geometry), args.repeats))
                spectra = None
        macs = g.numel() * args.kernel**2  # n_voxels · n_t · n_s
        weights_mb = (P.weight_forward.numel() + P.weight_back.numel()) * 4 / 1e6
        rows.append((s, tuple(vol_shape), t_build, t_fwd, t_back, macs, H.numel() * 4 / 1e6, weights_mb, t_fft))
        if s == voxels[-1]:
            P64 = lfdeconv.LightFieldProjector(H.double(), lenslet_period=(args.period, args.period))
            with torch.no_grad():
                ref = P64.forward_project(g.double(), image_shape=image)
                err = float((P.forward_project(g, image_shape=image).double() - ref).abs().max() / ref.abs().max())
    rate_mm2 = matmul_rate()  # again after, to see drift
    rate_ref = max(rate_mm, rate_mm2)  # the conservative reference: the faster of the two
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.nz} depths, {args.period}-pixel lenslets, "
          f"kernel {args.kernel}², image {args.image}², float32")
    print(f"matmul 4096² reference: {rate_mm / 1e9:.1f} / {rate_mm2 / 1e9:.1f} GMAC/s (before / after; fractions use the faster)")
    print(f"target: ≥ {TARGET_FRACTION:g} of the matmul rate")
    print("| voxels per lenslet s | volume | operation | seconds | effective GMAC/s | fraction of matmul rate | target met | set-up s | H MB | weights MB | FFT seconds | FFT fraction |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for s, vol, t_build, t_fwd, t_back, macs, h_mb, w_mb, t_fft in rows:
        for name, t, tf in (("forward H g", t_fwd, t_fft[0]), ("back projection Hᵀ f", t_back, t_fft[1])):
            frac = macs / t / rate_ref
            fft_cells = "– | –" if tf is None else f"{tf:.3f} | {macs / tf / rate_ref:.2f}"
            print(f"| {s} | {vol} | {name} | {t:.3f} | {macs / t / 1e9:.1f} | **{frac:.2f}** | "
                  f"{'yes' if frac >= TARGET_FRACTION else '**no**'} | {t_build:.2f} | {h_mb:.0f} | {w_mb:.0f} | {fft_cells} |")
    print(f"float32 vs float64 forward (s = {voxels[-1]}): max relative error {err:.2e}")


def table(args: argparse.Namespace) -> None:
    """Period × image × direction: effective MAC rate / same-run matmul rate, per-tap (before) and auto (now)."""
    gen = torch.Generator().manual_seed(0)
    ref = MatmulReference()
    rate_mm = ref.rate()
    rows = []
    for n in args.periods:
        k = 2 * round(6 * n) + 1
        H = torch.rand((args.nz, n, n, k, k), generator=gen)
        P = lfdeconv.LightFieldProjector(H)
        w_old = P.weight_back.contiguous()  # the back weight's layout before (tap matrices row-major)
        for L in args.lenslets:
            Y = L * n
            g = torch.rand((1, args.nz, Y, Y), generator=gen)
            f = torch.rand((1, Y, Y), generator=gen)
            macs = g.numel() * k * k
            geometry = fft_path.fft_geometry(P.grid, P.shape.kernel, (Y, Y), args.nz)
            spectra = None
            if fft_path.spectra_nbytes(geometry, 4) <= args.fft_max_gb * 1e9:
                spectra = fft_path.psf_spectra(P.H, P.grid, (Y, Y))
            runs = {
                ("forward", "tap"): lambda: fn.forward_project(g, P.weight_forward, P.period, P.shape.kernel, plan=P.plan, strategy="tap"),
                ("forward", "auto"): lambda: fn.forward_project(g, P.weight_forward, P.period, P.shape.kernel, plan=P.plan),
                ("back", "tap"): lambda: fn.back_project(f, w_old, P.period, P.kernel_t, strategy="tap"),
                ("back", "auto"): lambda: fn.back_project(f, P.weight_back, P.period, P.kernel_t, plan=P.plan),
            }
            if spectra is not None:
                runs["forward", "fft"] = lambda: fft_path.forward_project_fft(g, spectra, geometry)
                runs["back", "fft"] = lambda: fft_path.back_project_fft(f, spectra, geometry)
            with torch.no_grad():
                first = interleaved_best(runs, 1)  # warm-up; small cells repeat to fill about 0.3 s
                rounds = max(args.repeats, min(30, int(0.3 / max(min(first.values()), 1e-6))))
                local = [ref.rate()]  # a matmul next to this cell's timings, before and after
                t = interleaved_best(runs, rounds)
                local.append(ref.rate())
            for d in ("forward", "back"):
                C_out, C_in = (n * n, args.nz * n * n) if d == "forward" else (args.nz * n * n, n * n)
                chosen = fn.choose_strategy(P.weight_forward if d == "forward" else P.weight_back, L * L, False)
                r_fft = macs / t[d, "fft"] if (d, "fft") in t else None
                rows.append((n, k, L, d, macs / t[d, "tap"], macs / t[d, "auto"], chosen, t[d, "auto"], max(local), r_fft))
            print(f"  period {n}, {L} lenslets done", flush=True)
            spectra = None
        P = w_old = H = None  # free this period's weights before the next is built
    rate_mm2 = ref.rate()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.nz} depths, kernel 2·round(6n)+1, "
          f"13 × 13 taps, float32, best of ≥ {args.repeats} interleaved rounds")
    print(f"matmul 4096² reference: {rate_mm / 1e9:.1f} at the start, {rate_mm2 / 1e9:.1f} at the end, {ref.best / 1e9:.1f} the "
          "fastest; each cell's fractions use the faster of the two matmuls timed next to it")
    print(f"target: ≥ {TARGET_FRACTION:g} of the matmul rate (effective MACs n_voxels · n_t · n_s)")
    print("| period n | kernel | lenslets | image | direction | per-tap (before) | auto (now) | strategy chosen | now s | "
          "matmul next to it GMAC/s | target met | FFT |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n, k, L, d, r_old, r_new, chosen, t, rate, r_fft in rows:
        frac = r_new / rate
        fft_cell = "–" if r_fft is None else f"{r_fft / rate:.2f}"
        print(f"| {n} | {k} | {L} | {L * n}² | {d} | {r_old / rate:.2f} | **{frac:.2f}** | {chosen} | {t:.3f} | "
              f"{rate / 1e9:.0f} | {'yes' if frac >= TARGET_FRACTION else '**no**'} | {fft_cell} |")


def replot(table_path: str, figure_path: str) -> None:
    """Heat maps of a saved ``--table`` output: fraction of the matmul rate by period and image size.

    One panel per direction and path (per-tap before, automatic now); cells at or above the
    target are outlined (for "now" by the table's own unrounded verdict, for "before" by the
    printed two decimals). Reads the markdown rows the table mode prints.
    """
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    cells = {}
    with open(table_path, encoding="utf-8") as fh:
        for line in fh:
            parts = [c.strip().strip("*") for c in line.split("|")[1:-1]]
            if len(parts) < 7 or not parts[0].isdigit():
                continue
            n, lenslets, direction = int(parts[0]), int(parts[2]), parts[4]
            met_now = parts[10].lower() == "yes" if len(parts) > 10 else float(parts[6]) >= TARGET_FRACTION
            cells[direction, n, lenslets] = (float(parts[5]), float(parts[6]), met_now)
    if not cells:
        raise SystemExit(f"{table_path}: no rows of a --table output found")
    periods = sorted({k[1] for k in cells})
    sizes = sorted({k[2] for k in cells})
    fig = Figure(figsize=(11, 7.2), layout="constrained")
    axes = fig.subplots(2, 2)
    image = None
    for row, direction in enumerate(("forward", "back")):
        for col, (label, which) in enumerate((("per-tap GEMMs (before)", 0), ("automatic choice (now)", 1))):
            ax = axes[row, col]
            grid = np.full((len(periods), len(sizes)), np.nan)
            for i, n in enumerate(periods):
                for j, L in enumerate(sizes):
                    if (direction, n, L) in cells:
                        grid[i, j] = cells[direction, n, L][which]
            image = ax.imshow(grid, vmin=0, vmax=1, cmap="viridis", origin="lower", aspect="auto")
            for i in range(len(periods)):
                for j in range(len(sizes)):
                    v = grid[i, j]
                    if np.isnan(v):
                        continue
                    # now: the table's own verdict (unrounded); before: the printed two decimals
                    met = cells[direction, periods[i], sizes[j]][2] if which else v >= TARGET_FRACTION
                    ax.text(j, i, f"{v:.2f}", ha="center", va="center", color="black" if v > 0.55 else "white",
                            fontweight="bold" if met else "normal")
                    if met:
                        ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="white", linewidth=2))
            ax.set_xticks(range(len(sizes)), [str(L) for L in sizes])
            ax.set_yticks(range(len(periods)), [str(n) for n in periods])
            ax.set_xlabel("image size (lenslets across)")
            ax.set_ylabel("period (pixels per lenslet)")
            ax.set_title(f"{direction}: {label}")
    fig.colorbar(image, ax=axes, label="effective MAC rate / same-run 4096² matmul rate", shrink=0.8)
    fig.suptitle(f"Projector GEMM efficiency (outlined, bold: ≥ {TARGET_FRACTION:g}, the target)")
    fig.savefig(figure_path, dpi=110)
    print(f"wrote {figure_path}")


def psf_support(args: argparse.Namespace) -> None:
    """MACs and times of a real PSF's projections with and without the per-depth support plan."""
    H = torch.from_numpy(np.load(args.psf))
    n_z, n_y, n_x, n_t, n_s = H.shape
    t0 = time.perf_counter()
    P = lfdeconv.LightFieldProjector(H)
    t_build = time.perf_counter() - t0
    plan = P.plan
    Y = X = args.image
    g = torch.rand((1, n_z, Y, X), generator=torch.Generator().manual_seed(0))
    f = torch.rand((1, Y, X), generator=torch.Generator().manual_seed(1))
    blocks = -(-Y // n_y) * -(-X // n_x)  # output blocks of either direction on one grid
    # per-depth kernel boxes (the union over classes of each depth's nonzeros)
    boxes = []
    for z in range(n_z):
        flat = H[z].reshape(n_y * n_x, n_t * n_s)
        s = ((flat.amax(0) != 0) | (flat.amin(0) != 0)).view(n_t, n_s)
        r, c = s.any(1).nonzero(), s.any(0).nonzero()
        boxes.append(int(r.max() - r.min() + 1) * int(c.max() - c.min() + 1) if len(r) else 0)
    eff = Y * X * n_t * n_s * n_z
    eff_depth = Y * X * sum(boxes)
    ref = MatmulReference()
    rate_mm = ref.rate()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; PSF {tuple(H.shape)} ({H.numel() * 4 / 1e9:.2f} GB), "
          f"image {Y} × {X}; projector built in {t_build:.1f} s; weights {(P.weight_forward.numel() + P.weight_back.numel()) * 4 / 1e9:.2f} GB")
    runs, meta = {}, []
    for d, w, prefix in (("forward", P.weight_forward, plan.forward), ("back", P.weight_back, plan.back)):
        full = fn.TapPrefix.full(w)
        padded, executed = full.macs_per_column() * blocks, prefix.macs_per_column() * blocks
        skip = fn.DepthPlan(plan.order, prefix if d == "forward" else plan.forward, prefix if d == "back" else None)
        none = fn.DepthPlan(plan.order, full, full if d == "back" else None)
        cases = [("padded, per tap (before)", none, "tap", padded), ("per-depth support, per tap", skip, "tap", executed)]
        cases.append(("per-depth support, auto (" + fn.choose_strategy(w, blocks, False) + ")", skip, "auto", executed))
        for name, q, strategy, m in cases:
            if d == "forward":
                runs[d, name] = lambda w=w, q=q, s=strategy: fn.forward_project(g, w, P.period, P.shape.kernel, plan=q, strategy=s)
            else:
                runs[d, name] = lambda w=w, q=q, s=strategy: fn.back_project(f, w, P.period, P.kernel_t, plan=q, strategy=s)
            meta.append((d, name, m, padded))
    with torch.no_grad():
        t = interleaved_best(runs, args.repeats)  # the cases in turn, so a slow spell hits them alike
    rate_mm2 = ref.rate()
    rate = max(rate_mm, rate_mm2)
    print(f"matmul 4096² reference: {rate_mm / 1e9:.1f} before, {rate_mm2 / 1e9:.1f} after (fractions use the faster)")
    print("| direction | GEMMs | MACs executed (fraction of padded) | seconds | speed-up over padded | "
          "fraction of matmul (MACs of each depth's own box) |")
    print("|---|---|---|---|---|---|")
    for d, name, m, padded in meta:
        t_pad = t[d, "padded, per tap (before)"]
        print(f"| {d} | {name} | {m:.3e} ({m / padded:.2f}) | {t[d, name]:.2f} | {t_pad / t[d, name]:.2f}× | "
              f"{eff_depth / t[d, name] / rate:.2f} |")
    print(f"MACs per projection: padded {padded:.3e}, executed {executed:.3e}, effective {eff:.3e} (definition, "
          f"the common {n_t} × {n_s} kernel), {eff_depth:.3e} (each depth's own box)")
    print(f"padded / executed MACs: {padded / executed:.2f}; depth order {plan.order}")


if __name__ == "__main__":
    main()
