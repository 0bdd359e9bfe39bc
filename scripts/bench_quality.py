"""Reconstruction quality against ground truth, without the inverse crime, and artifacts on real data.

Simulated part. Each scene of :mod:`lfdeconv.simulate.scenes` (physical units) is imaged by a model
that is *not* the reconstruction's:

- the truth is rendered at one voxel per pixel on **3× finer depths** (planes at ``z_k − Δ/3, z_k,
  z_k + Δ/3`` around each reconstruction depth ``z_k``), with 3-point sub-voxel supersampling per axis;
- its PSF is simulated at those depths with a **larger, less truncated kernel** (support threshold
  1e-4 of each depth's peak, against the reconstruction's 1e-3; for the 40× geometry the kernels
  are larger than the field);
- the image gets **Poisson noise** (the clean image's 99.9th percentile at ``--photons``), a camera
  offset of 100 ADU and Gaussian read noise of 1.5 ADU; the reconstruction models the offset as its
  background (as from a dark frame).

Each method's volume is compared with the scene rendered on the method's own grid (depth planes of
thickness Δ sampled at the same three sub-planes, so it is the mean of the fine truth's planes;
lateral voxels of a coarse grid at their true centres). Figures: Pearson and NRMSE (one fitted
scale) over the volume and per plane, the native plane's light over its neighbours'
(:func:`~lfdeconv.reconstruct.metrics.native_plane_ratio`; the truth's own value beside it), the
share of the native plane's spectral power at lenslet harmonics
(:func:`~lfdeconv.reconstruct.metrics.harmonic_share`), and the time as a multiple of plain RL-30 on
the pixel grid in the same run (seconds in the JSON, with a 1024³ float32 matmul timed at the start
as the machine's yardstick).

Real part (``--real``): every method on the vesicle (configs/guv_experimental.yaml; agreement with
napari-LF's output_stack-10.tif, reversed into lfdeconv's z order) and the sea urchin
(configs/sea_urchin.yaml), through ``python -m lfdeconv run`` with the method's ``--set`` keys;
artifact figures at the native plane(s) and the run's own reconstruct time.

    python scripts/bench_quality.py                        # simulated, both optics: docs/quality_bench.{json,png}
    python scripts/bench_quality.py --real                 # plus the real data (a few minutes per method)
    python scripts/bench_quality.py --quick --out /tmp/q   # a seconds-long smoke run (small optics, tiny field)
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lfdeconv import LightFieldProjector  # noqa: E402
from lfdeconv.raw.sensor import rectified_optics  # noqa: E402
from lfdeconv.reconstruct import RichardsonLucy  # noqa: E402
from lfdeconv.reconstruct.antialias import widths_for_optics  # noqa: E402
from lfdeconv.reconstruct.metrics import (  # noqa: E402
    harmonic_share,
    native_plane_ratio,
    native_planes,
    truth_agreement,
)
from lfdeconv.simulate import OpticsParams, load_optics  # noqa: E402
from lfdeconv.simulate.cache import cached_simulate_psf  # noqa: E402
from lfdeconv.simulate.scenes import VolumeGrid, make_scene  # noqa: E402

OFFSET_ADU = 100.0
READ_NOISE_ADU = 1.5
DEPTH_FACTOR = 3


# ---------------------------------------------------------------- geometries and scenes
@dataclass(frozen=True)
class Geometry:
    """An optical set-up and a field: ``lenslets`` per side, reconstruction ``depths_um`` (0 among them)."""

    name: str
    label: str
    optics: OpticsParams
    lenslets: int
    depths_um: tuple[float, ...]
    scenes: tuple[str, ...]
    recon_threshold: float = 1e-3   # the run's default kernel crop (of each depth's peak)
    truth_threshold: float = 1e-4   # ten times lower: a larger, untruncated kernel for the truth
    sim_depths_um: tuple[float, ...] | None = None  # simulate at these (a superset, shared by cache), keep depths_um

    @property
    def N(self) -> int:
        return int(self.optics.period[1])

    @property
    def pixel_um(self) -> float:
        return float(self.optics.voxel_pitch_um[1])

    @property
    def image_shape(self) -> tuple[int, int]:
        return (self.lenslets * self.N, self.lenslets * self.N)

    @property
    def spacing_um(self) -> float:
        return float(self.depths_um[1] - self.depths_um[0])


def air_40x_optics(pixels_per_lenslet: int = 11) -> OpticsParams:
    """A 40× / 0.9 air objective with 100 µm f/22 lenslets (f-number matched: 40 / (2 · 0.9) ≈ 22), 520 nm."""
    return OpticsParams(magnification=40.0, na=0.9, wavelength_um=0.52, pitch_um=100.0, f_microlens_um=2200.0,
                        pixel_um=100.0 / pixels_per_lenslet, immersion_index=1.0)


def geometries(quick: bool) -> list[Geometry]:
    if quick:
        tiny = load_optics("small").replace(pixel_um=45.5 / 5)          # 5 px per lenslet: few classes
        return [Geometry("quick", "small optics at 5 px per lenslet (smoke test)", tiny, 6,
                         (-4.0, 0.0, 4.0), ("shell", "uniform_slab"), recon_threshold=1e-2, truth_threshold=1e-3)]
    all_scenes = ("shell", "beads", "tubes", "textured_slab", "uniform_slab", "textured_blob")
    vesicle = rectified_optics(ROOT / "configs/optics/guv_60x_na12.yaml", 8)
    return [
        Geometry("vesicle", "60× / 1.2 water (the vesicle's), 8 px per lenslet", vesicle, 10,
                 tuple(np.round(np.arange(-4.5, 4.51, 1.5), 3)), ("shell", "uniform_slab", "beads", "textured_slab"),
                 sim_depths_um=tuple(np.round(np.arange(-6.0, 6.01, 1.5), 3))),
        Geometry("air40x", "40× / 0.9 air, 9 px per lenslet, kernels larger than the field", air_40x_optics(9), 10,
                 tuple(np.round(np.arange(-9.0, 9.01, 1.8), 3)), ("tubes", "uniform_slab", "beads", "textured_slab")),
    ]


def scene_for(kind: str, geom: Geometry, rng: np.random.Generator):
    """The scene ``kind`` in the geometry's field (objects kept off the outer lenslet and the outer depths)."""
    half_xy = geom.lenslets * geom.N * geom.pixel_um / 2
    m = geom.N * geom.pixel_um
    z_lo, z_hi = geom.depths_um[0] + geom.spacing_um / 2, geom.depths_um[-1] - geom.spacing_um / 2
    box = ((z_lo, z_hi), (-half_xy + m, half_xy - m), (-half_xy + m, half_xy - m))
    params: dict = {}
    if kind == "shell":
        params = {"radius_um": min(0.38 * (2 * half_xy - 2 * m), 0.95 * (z_hi - z_lo) / 2),
                  "thickness_um": 0.5}
    elif kind in ("uniform_slab", "textured_slab"):
        params = {"z_um": 0.0, "thickness_um": 1.0}
    elif kind == "beads":
        params = {"count": 25}
    return make_scene(kind, box, rng, **params)


# ---------------------------------------------------------------- methods
@dataclass(frozen=True)
class Method:
    """A reconstruction: ``s`` voxels per lenslet (None: one per pixel), RL iterations, options, and the
    ``lfdeconv run`` keys that give it on real data. ``solve(projector, image, context)`` replaces RL."""

    name: str
    s: int | None = None
    iterations: int = 30
    antialias: str | None = None          # the widths model (antialias.WIDTH_MODELS), None: no filter
    antialias_target: str = "estimate"    # what the filter low-passes: the estimate or the update
    run_keys: tuple[str, ...] = ()
    solve: Callable | None = None


def methods(quick: bool) -> list[Method]:
    rl = [Method("RL 30", iterations=30, run_keys=("reconstruction.iterations=30",)),
          Method("RL 15", iterations=15, run_keys=("reconstruction.iterations=15",)),
          Method("RL 8", iterations=8, run_keys=("reconstruction.iterations=8",)),
          Method("RL 30 + antialias", iterations=30, antialias="blur",
                 run_keys=("reconstruction.iterations=30", "reconstruction.antialias=true",
                           "reconstruction.antialias_target=estimate")),
          Method("RL 30 + antialias (footprint)", iterations=30, antialias="footprint",
                 run_keys=("reconstruction.iterations=30", "reconstruction.antialias=true",
                           "reconstruction.antialias_target=estimate", "reconstruction.antialias_model=footprint")),
          Method("RL 30 + antialias on update", iterations=30, antialias="blur", antialias_target="update",
                 run_keys=("reconstruction.iterations=30", "reconstruction.antialias=true")),
          Method("RL 30, s=4", s=4, iterations=30, run_keys=("reconstruction.iterations=30", "scene.voxels_per_lenslet=4")),
          Method("RL 30, s=3", s=3, iterations=30, run_keys=("reconstruction.iterations=30", "scene.voxels_per_lenslet=3")),
          Method("RL 30, s=4 + antialias (footprint)", s=4, iterations=30, antialias="footprint",
                 run_keys=("reconstruction.iterations=30", "scene.voxels_per_lenslet=4", "reconstruction.antialias=true",
                           "reconstruction.antialias_target=estimate", "reconstruction.antialias_model=footprint")),
          Method("RL 30, s=3 + antialias (footprint)", s=3, iterations=30, antialias="footprint")]
    if quick:
        return [rl[0], rl[3], Method("RL 30, s=3", s=3, iterations=30)]
    return rl


# ---------------------------------------------------------------- the simulation
@dataclass
class Problem:
    """One geometry's PSFs (cached on disk by the PSF cache) and projectors, built on first use."""

    geom: Geometry
    truth_psf: object = None
    recon: dict = field(default_factory=dict)  # s -> (projector, psf)

    def __post_init__(self) -> None:
        self.fine_depths = self._fine(self.geom.depths_um)
        self._truth_projector: LightFieldProjector | None = None

    def _fine(self, depths) -> list[float]:
        z = np.asarray(depths)
        d = self.geom.spacing_um / DEPTH_FACTOR
        return [float(round(v, 6)) for v in (z[:, None] + d * (np.arange(DEPTH_FACTOR) - DEPTH_FACTOR // 2)).ravel()]

    def _simulate(self, depths: list[float], sim_depths: list[float], **options) -> tuple[torch.Tensor, object]:
        """``H`` at ``depths``, simulated (through the cache) at the superset ``sim_depths`` and cut to the
        kept depths and their largest kernel support."""
        psf = cached_simulate_psf(self.geom.optics, sim_depths, **options).psf
        keep = [sim_depths.index(z) for z in depths]
        rows = max(psf.supports[k][0] for k in keep)
        cols = max(psf.supports[k][1] for k in keep)
        n_t, n_s = psf.H.shape[-2:]
        t0, s0 = (n_t - rows) // 2, (n_s - cols) // 2
        return psf.H[keep][..., t0:t0 + rows, s0:s0 + cols].contiguous(), psf

    @property
    def truth_projector(self) -> LightFieldProjector:
        if self._truth_projector is None:
            t0 = time.perf_counter()
            sim = self._fine(self.geom.sim_depths_um or self.geom.depths_um)
            H, _ = self._simulate(self.fine_depths, sim, support_threshold=self.geom.truth_threshold)
            self._truth_projector = LightFieldProjector(H, lenslet_period=self.geom.optics.period)
            print(f"[{self.geom.name}] truth PSF {tuple(H.shape)} in {time.perf_counter() - t0:.0f} s", flush=True)
        return self._truth_projector

    def projector(self, s: int | None) -> tuple[LightFieldProjector, object]:
        s_eff = self.geom.N if s is None or s >= self.geom.N else s
        if s_eff not in self.recon:
            t0 = time.perf_counter()
            H, psf = self._simulate(list(self.geom.depths_um), list(self.geom.sim_depths_um or self.geom.depths_um),
                                    support_threshold=self.geom.recon_threshold,
                                    voxels_per_lenslet=None if s_eff == self.geom.N else s_eff)
            P = LightFieldProjector(H, background=OFFSET_ADU, lenslet_period=self.geom.optics.period)
            print(f"[{self.geom.name}] reconstruction PSF s={s_eff} {tuple(H.shape)} in {time.perf_counter() - t0:.0f} s", flush=True)
            self.recon[s_eff] = (P, psf)
        return self.recon[s_eff]

    def recon_grid(self, s: int | None) -> VolumeGrid:
        """The reconstruction volume's grid in µm (voxel centres per docs/guides/voxel-grids.md), image centred on 0."""
        P, _ = self.projector(s)
        N, px = self.geom.N, self.geom.pixel_um
        s_eff = P.grid.x.voxels
        shape = tuple(P.volume_shape(self.geom.image_shape))
        step = N / s_eff * px
        centre = (self.geom.image_shape[0] - 1) / 2 * px
        first = (N / (2 * s_eff) - 0.5) * px - centre
        return VolumeGrid(shape, (self.geom.spacing_um, step, step), (self.geom.depths_um[0], first, first))

    def truth_grid(self) -> VolumeGrid:
        Y, X = self.geom.image_shape
        d = self.geom.spacing_um / DEPTH_FACTOR
        return VolumeGrid.regular((len(self.fine_depths), Y, X), (d, self.geom.pixel_um, self.geom.pixel_um),
                                  (self.fine_depths[0], -(Y - 1) / 2 * self.geom.pixel_um, -(X - 1) / 2 * self.geom.pixel_um))

    def image(self, scene, photons: float, rng: np.random.Generator, cache: Path | None = None) -> np.ndarray:
        """The noisy camera frame (ADU, float32) of ``scene`` through the truth model (read from ``cache``
        where an earlier run of the same geometry, scene and seed left it)."""
        if cache is not None and cache.exists():
            return np.load(cache)
        frame = self._image(scene, photons, rng)
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            np.save(cache, frame)
        return frame

    def _image(self, scene, photons: float, rng: np.random.Generator) -> np.ndarray:
        truth = scene.render(self.truth_grid(), supersample=3)
        with torch.no_grad():
            clean = self.truth_projector.forward_project(torch.from_numpy(truth).float()).double().numpy()
        scale = photons / max(float(np.percentile(clean, 99.9)), 1e-30)
        frame = rng.poisson(np.clip(clean * scale, 0, None)) + OFFSET_ADU + rng.normal(0, READ_NOISE_ADU, clean.shape)
        return frame.astype(np.float32)


def reconstruct(problem: Problem, method: Method, image: np.ndarray) -> tuple[np.ndarray, float]:
    P, psf = problem.projector(method.s)
    t0 = time.perf_counter()
    if method.solve is not None:
        volume = method.solve(P, torch.from_numpy(image), {"psf": psf, "geometry": problem.geom})
    else:
        widths = None if method.antialias is None else widths_for_optics(
            problem.geom.optics, problem.geom.depths_um, psf.voxel_um, model=method.antialias)
        rl = RichardsonLucy(P, max_iter=method.iterations, antialias=widths is not None, antialias_widths=widths,
                            antialias_target=method.antialias_target)
        volume = rl(torch.from_numpy(image))
    seconds = time.perf_counter() - t0
    return volume.double().numpy(), seconds


def artifact_figures(volume: np.ndarray, depths_um, period: float) -> dict:
    """Native plane(s) light over neighbours, and the harmonic share at the native plane(s) and beside them."""
    native = native_planes(depths_um)
    out = {"native_planes": native}
    if not native:
        return out
    out["native_ratio"] = native_plane_ratio(volume, native)
    out["harmonic_share_native"] = float(np.mean([harmonic_share(volume[k], period) for k in native]))
    beside = [k for k in (native[0] - 1, native[-1] + 1) if 0 <= k < len(volume)]
    out["harmonic_share_neighbours"] = float(np.mean([harmonic_share(volume[k], period) for k in beside]))
    return out


def simulated_rows(geom: Geometry, method_list: list[Method], photons: float, seed: int,
                   image_cache: Path | None = None, planes: dict | None = None,
                   partial: Path | None = None) -> list[dict]:
    """One row per scene and method; ``planes`` (if given) collects each volume's native plane and the truth's,
    keyed ``geometry/scene/method``."""
    problem = Problem(geom)
    rows = []
    for i, kind in enumerate(geom.scenes):
        scene = scene_for(kind, geom, np.random.default_rng(seed + i))
        cached = None if image_cache is None else image_cache / f"{geom.name}-{kind}-seed{seed}-photons{photons:g}.npy"
        image = problem.image(scene, photons, np.random.default_rng(seed + 100 + i), cached)
        reference_s = None
        for method in method_list:
            volume, seconds = reconstruct(problem, method, image)
            grid = problem.recon_grid(method.s)
            truth = scene.render(grid, supersample=3)
            period = geom.N * geom.pixel_um / grid.voxel_um[1]
            row = {"geometry": geom.name, "scene": kind, "method": method.name, "seconds": seconds,
                   "voxels_per_lenslet": round(period, 6), **truth_agreement(truth, volume),
                   **artifact_figures(volume, geom.depths_um, period),
                   "truth": artifact_figures(truth, geom.depths_um, period)}
            if method.name == "RL 30":
                reference_s = seconds
            row["time_vs_rl30"] = seconds / reference_s if reference_s else float("nan")
            rows.append(row)
            if partial is not None:  # what is done so far, for a run cut short
                partial.write_text(json.dumps(rows, indent=1, default=float))
            nat = row["native_planes"]
            if planes is not None and nat:
                planes[f"{geom.name}/{kind}/{method.name}"] = volume[nat[0]].astype(np.float32)
                planes.setdefault(f"{geom.name}/{kind}/truth s={row['voxels_per_lenslet']:g}", truth[nat[0]].astype(np.float32))
            print(f"[{geom.name}] {kind:14s} {method.name:22s} pearson {row['pearson']:.3f} nrmse {row['nrmse']:.3f} "
                  f"native {row.get('native_ratio', float('nan')):.2f} (truth {row['truth'].get('native_ratio', float('nan')):.2f}) "
                  f"harmonics {100 * row.get('harmonic_share_native', float('nan')):.1f} % time {row['time_vs_rl30']:.2f}×", flush=True)
    return rows


# ---------------------------------------------------------------- real data
REAL = {
    "guv": {"config": ROOT / "configs/guv_experimental.yaml", "pitch_um": 100.0 / 60.0,
            "napari": ROOT / "examples/guv/output_stack-10.tif"},
    "sea_urchin": {"config": ROOT / "configs/sea_urchin.yaml", "pitch_um": 125.0 / 20.0, "napari": None},
}


def napari_agreement(volume: np.ndarray, voxel_um: float, reference: Path) -> dict:
    """Mean plane correlation with napari-LF's stack (4 voxels per lenslet, reversed into lfdeconv's z order)."""
    import tifffile
    from scipy.ndimage import zoom

    from lfdeconv.reconstruct.metrics import match_grid, plane_correlations

    ref = tifffile.imread(reference).astype(np.float64)[::-1]
    factor = voxel_um / (100.0 / 60.0 / 4)
    ours = zoom(volume, (1, factor, factor), order=1) if abs(factor - 1) > 1e-6 else volume
    a, b, _ = match_grid(ours, ref, 1)
    corr = plane_correlations(a, b)
    return {"napari_mean_plane_corr": float(np.nanmean(corr)), "napari_plane_corr": [float(c) for c in corr]}


def real_rows(method_list: list[Method], workdir: Path, extra_keys: tuple[str, ...] = ()) -> list[dict]:
    from lfdeconv.io import read_volume

    rows = []
    for name, spec in REAL.items():
        for method in method_list:
            if method.solve is not None and not method.run_keys:
                continue
            out = workdir / f"{name}-{method.name.replace(' ', '_').replace(',', '').replace('+', 'p').replace('=', '')}"
            cmd = [sys.executable, "-m", "lfdeconv", "run", str(spec["config"]), "--set", f"output.dir={out}",
                   "--set", "output.figure=null"]
            grid_key = ("scene.lateral_grid=pixels",) if method.s is None else ()   # the pixel grid, as before
            for key in method.run_keys + grid_key + extra_keys:
                cmd += ["--set", key]
            t0 = time.perf_counter()
            done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if done.returncode:
                print(f"[{name}] {method.name}: the run failed:\n{done.stderr[-2000:]}", flush=True)
                continue
            volume, info = read_volume(out / "volume.tif")
            metrics = json.loads((out / "metrics.json").read_text())
            voxel = float(info.spacing_um[-1])
            row = {"data": name, "method": method.name, "run_keys": list(method.run_keys + extra_keys), "wall_s": wall,
                   "reconstruct_s": _reconstruct_seconds(metrics), "voxel_um": voxel,
                   **artifact_figures(volume.astype(np.float64), list(info.depths_um), spec["pitch_um"] / voxel)}
            if spec["napari"] is not None:
                row.update(napari_agreement(volume.astype(np.float64), voxel, spec["napari"]))
            rows.append(row)
            print(f"[{name}] {method.name:22s} native {row.get('native_ratio', float('nan')):.2f}× "
                  f"harmonics {100 * row.get('harmonic_share_native', float('nan')):.1f} % "
                  f"(beside {100 * row.get('harmonic_share_neighbours', float('nan')):.1f} %)"
                  + (f" napari-LF {row['napari_mean_plane_corr']:.3f}" if "napari_mean_plane_corr" in row else ""), flush=True)
    return rows


def _reconstruct_seconds(metrics: dict) -> float:
    times = metrics.get("timings_s") or {}
    for key, value in times.items():
        if key.startswith("reconstruct"):
            return float(value)
    return float("nan")


# ---------------------------------------------------------------- report
def matmul_seconds() -> float:
    a = torch.rand(1024, 1024)
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - t0)
    return best


def markdown(rows: list[dict], real: list[dict]) -> str:
    lines = ["| optics | scene | method | Pearson | NRMSE | native-plane Pearson | native light × (truth) | "
             "harmonic share native (beside) | time × RL 30 |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        nat = r["native_planes"]
        nat_p = np.mean([r["pearson_planes"][k] for k in nat]) if nat else float("nan")
        lines.append(f"| {r['geometry']} | {r['scene']} | {r['method']} | {r['pearson']:.3f} | {r['nrmse']:.3f} | {nat_p:.3f} | "
                     f"{r.get('native_ratio', float('nan')):.2f} ({r['truth'].get('native_ratio', float('nan')):.2f}) | "
                     f"{100 * r.get('harmonic_share_native', float('nan')):.1f} % ({100 * r.get('harmonic_share_neighbours', float('nan')):.1f} %) | "
                     f"{r['time_vs_rl30']:.2f} |")
    if real:
        lines += ["", "| data | method | native light × neighbours | harmonic share native (beside) | napari-LF mean plane corr | reconstruct s |",
                  "|---|---|---|---|---|---|"]
        for r in real:
            lines.append(f"| {r['data']} | {r['method']} | {r.get('native_ratio', float('nan')):.2f} | "
                         f"{100 * r.get('harmonic_share_native', float('nan')):.1f} % ({100 * r.get('harmonic_share_neighbours', float('nan')):.1f} %) | "
                         f"{r.get('napari_mean_plane_corr', float('nan')):.3f} | {r['reconstruct_s']:.1f} |")
    return "\n".join(lines)


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    geoms = sorted({r["geometry"] for r in rows}, key=[r["geometry"] for r in rows].index)
    fig, axes = plt.subplots(len(geoms), 3, figsize=(14, 3.6 * len(geoms)), squeeze=False)
    for g, ax in zip(geoms, axes):
        sel = [r for r in rows if r["geometry"] == g]
        scenes = sorted({r["scene"] for r in sel}, key=[r["scene"] for r in sel].index)
        names = sorted({r["method"] for r in sel}, key=[r["method"] for r in sel].index)
        width = 0.8 / len(names)
        for j, name in enumerate(names):
            vals = [next((r for r in sel if r["scene"] == sc and r["method"] == name), None) for sc in scenes]
            x = np.arange(len(scenes)) + j * width
            ax[0].bar(x, [v["pearson"] if v else np.nan for v in vals], width, label=name)
            ax[1].bar(x, [v.get("native_ratio", np.nan) / v["truth"].get("native_ratio", np.nan) if v else np.nan for v in vals], width)
            ax[2].bar(x, [100 * v.get("harmonic_share_native", np.nan) if v else np.nan for v in vals], width)
        for a, title in zip(ax, ("Pearson vs truth (volume)", "native-plane light ÷ truth's", "native-plane power at lenslet harmonics, %")):
            a.set_xticks(np.arange(len(scenes)) + 0.4 - width / 2)
            a.set_xticklabels(scenes, rotation=20, fontsize=8)
            a.set_title(f"{g}: {title}", fontsize=9)
            a.grid(alpha=0.3, axis="y")
        ax[1].axhline(1.0, color="k", lw=0.8)
        ax[0].set_ylim(0, 1)
        ax[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plane_figure(planes: dict, path: Path) -> None:
    """The native plane of every method beside the truth's, one row per geometry and scene."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(planes)
    groups = sorted({k.rsplit("/", 1)[0] for k in keys}, key=[k.rsplit("/", 1)[0] for k in keys].index)
    cols = max(sum(1 for k in keys if k.rsplit("/", 1)[0] == g) for g in groups)
    fig, axes = plt.subplots(len(groups), cols, figsize=(1.9 * cols, 2.1 * len(groups)), squeeze=False)
    for ax_row, g in zip(axes, groups):
        sel = [k for k in keys if k.rsplit("/", 1)[0] == g]
        sel = [k for k in sel if "/truth" in k][:1] + [k for k in sel if "/truth" not in k]
        for ax, k in zip(ax_row, sel):
            ax.imshow(planes[k], cmap="magma")
            ax.set_title(k.rsplit("/", 1)[1], fontsize=7)
        for ax in ax_row:
            ax.set_xticks([])
            ax.set_yticks([])
        ax_row[0].set_ylabel(g, fontsize=8)
    fig.suptitle("native plane (z = 0): truth and each method", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small optics, a tiny field, three methods: seconds")
    ap.add_argument("--real", action="store_true", help="also run every method on the vesicle and the sea urchin")
    ap.add_argument("--real-only", action="store_true", help="only the real data")
    ap.add_argument("--geometry", nargs="*", default=None, help="names of the geometries to run (default all)")
    ap.add_argument("--methods", nargs="*", default=None, help="names of the methods to run (default all)")
    ap.add_argument("--photons", type=float, default=400.0, help="the clean image's 99.9th percentile, photons")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--image-cache", default=None, help="keep the simulated camera frames here and reuse them")
    ap.add_argument("--out", default=str(ROOT / "docs" / "quality_bench"), help="output stem: .json, .md, .png")
    args = ap.parse_args(argv)
    torch.manual_seed(args.seed)
    method_list = [m for m in methods(args.quick) if args.methods is None or m.name in args.methods]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    yardstick = matmul_seconds()
    rows: list[dict] = []
    planes: dict = {}
    if not args.real_only:
        for geom in geometries(args.quick):
            if args.geometry is None or geom.name in args.geometry:
                rows += simulated_rows(geom, method_list, args.photons, args.seed,
                                       None if args.image_cache is None else Path(args.image_cache), planes,
                                       Path(args.out).with_suffix(f".{geom.name}.partial.json"))
    real: list[dict] = []
    if args.real or args.real_only:
        with tempfile.TemporaryDirectory(prefix="bench-quality-") as tmp:
            real = real_rows(method_list, Path(tmp))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {"rows": rows, "real": real, "matmul_1024_s": yardstick, "photons": args.photons, "offset_adu": OFFSET_ADU,
              "read_noise_adu": READ_NOISE_ADU,
              "depth_factor": DEPTH_FACTOR, "torch": torch.__version__, "threads": torch.get_num_threads(),
              "command": " ".join(["python", "scripts/bench_quality.py"] + (argv if argv is not None else sys.argv[1:]))}
    out.with_suffix(".json").write_text(json.dumps(record, indent=1, default=float))
    table = markdown(rows, real)
    out.with_suffix(".md").write_text(table + "\n")
    if rows:
        figure(rows, out.with_suffix(".png"))
        np.savez_compressed(out.with_suffix(".npz"), **{k.replace("/", "|"): v for k, v in planes.items()})
        plane_figure(planes, out.parent / (out.name + "_planes.png"))
    print(table)
    print(f"wrote {out.with_suffix('.json')}, .md" + (", .png" if rows else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
