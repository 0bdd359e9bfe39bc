"""Light-field reconstruction written as a training loop: optimizer, LR schedule, logs, checkpoints, resume.

The volume is an ``nn.Parameter`` (:class:`lfdeconv.reconstruct.gradient.GradientReconstruction`)
fitted by a ``torch.optim`` optimizer under a ``torch.optim.lr_scheduler`` schedule. Every
``train.log_every`` steps a log line is printed; every ``train.checkpoint_every`` steps a
checkpoint (volume, optimizer, scheduler, step, RNG states, history, config) is written to
``<output_dir>/checkpoints/``. ``--resume`` continues from a checkpoint and gives the same result,
bit for bit, as a run that was never interrupted. The final volume is an ImageJ TIFF (ZYX).

Without ``data.psf``/``data.image`` it builds a small synthetic problem from the seed: a PSF
(a random smooth one of shape ``synthetic.psf_shape`` by default, or with
``--set synthetic.psf=simulate`` the wave-optics simulator's ``small`` preset) and a phantom of a
few beads, forward-projected with Poisson noise. So it runs with no files::

    python scripts/train_reconstruct.py                               # configs/train_reconstruct.yaml
    python scripts/train_reconstruct.py --steps 500 --lr 0.1 --optimizer adam --tv 0.01
    python scripts/train_reconstruct.py --set scheduler.name=step --set scheduler.step_size=50
    python scripts/train_reconstruct.py --steps 300 --stop-after 100  # a run in pieces ...
    python scripts/train_reconstruct.py --steps 300 --resume runs/train_reconstruct   # ... resumed
    python scripts/train_reconstruct.py --psf H.npz --image lf.tif --background 100

Outputs in ``output_dir``: ``reconstruction.tif``, ``history.json`` (loss per step),
``config.yaml`` (the resolved config), ``checkpoints/step_NNNNNN.pt`` and ``checkpoints/last.pt``;
for the synthetic problem also ``truth.tif`` and ``image.tif``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np
import torch
import yaml

from lfdeconv import LightFieldProjector
from lfdeconv.reconstruct.gradient import GradientReconstruction, NonFiniteError, make_optimizer
from lfdeconv.reconstruct.regularizers import RegularizerConfig
from lfdeconv.config.schema import ConfigError, from_mapping, to_mapping

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "train_reconstruct.yaml"
CHECKPOINT_VERSION = 1


# -- configuration -------------------------------------------------------------------------------


@dataclass(frozen=True)
class SyntheticConfig:
    """The synthetic problem built when no data are given (all from the run's seed).

    psf : ``"random"`` (a random smooth PSF, fast: the default run takes a few seconds),
        ``"simulate"`` (the wave-optics simulator's preset ``optics`` at ``depths_um``; its
        kernels are about 65 × 65, so each step costs about 10× more) or ``"auto"`` (simulate
        when ``lfdeconv.simulate`` imports, else random).
    psf_shape : ``(n_z, n_y, n_x, n_t, n_s)`` of the random smooth PSF.
    optics, depths_um : simulator preset and depths (µm) for ``psf: simulate``.
    image_shape : ``(Y, X)`` of the image in pixels.
    beads, bead_sigma_px : number of beads and their Gaussian radius in voxels.
    photons : expected counts from the beads in the whole image (sets the noise level).
    background : expected background counts per pixel (kept in the model, not subtracted).
    """

    psf: Literal["auto", "simulate", "random"] = "random"
    psf_shape: tuple[int, int, int, int, int] = (3, 5, 5, 15, 15)
    optics: str = "small"
    depths_um: tuple[float, ...] = (-6.0, 0.0, 6.0)
    image_shape: tuple[int, int] = (48, 48)
    beads: int = 6
    bead_sigma_px: float = 1.0
    photons: float = 200000.0
    background: float = 2.0

    def __post_init__(self) -> None:
        if min(self.psf_shape) < 1 or min(self.image_shape) < 1:
            raise ValueError("psf_shape and image_shape must be positive sizes")
        if self.beads < 1 or self.bead_sigma_px <= 0 or self.photons <= 0 or self.background < 0:
            raise ValueError("beads ≥ 1, bead_sigma_px > 0, photons > 0 and background ≥ 0 are required")


@dataclass(frozen=True)
class DataConfig:
    """Measured data. Give both ``psf`` and ``image`` (paths), or neither for the synthetic problem.

    psf : PSF file read with :func:`lfdeconv.io.read_psf` (npz, TIFF, MATLAB).
    image : light-field image TIFF ``(Y, X)`` read with :func:`lfdeconv.io.read_image`.
    background : expected background counts per pixel (in the model ``H g + b``).
    clamp_negative : set negative pixels to 0 instead of refusing the image.
    dtype : compute dtype.
    """

    psf: str | None = None
    image: str | None = None
    background: float = 0.0
    clamp_negative: bool = False
    dtype: Literal["float32", "float64"] = "float32"

    def __post_init__(self) -> None:
        if (self.psf is None) != (self.image is None):
            raise ValueError("give both data.psf and data.image, or neither (for the synthetic problem)")
        if not (self.background >= 0 and math.isfinite(self.background)):
            raise ValueError(f"background must be finite and ≥ 0, got {self.background}")


@dataclass(frozen=True)
class ModelConfig:
    """The objective (see :mod:`lfdeconv.reconstruct.gradient`)."""

    loss: Literal["poisson", "least_squares"] = "poisson"
    nonnegativity: Literal["softplus", "exp", "square", "clamp"] = "exp"
    intensity_floor: float = 1e-6
    regularizer: RegularizerConfig = field(default_factory=RegularizerConfig)


@dataclass(frozen=True)
class OptimizerConfig:
    """``torch.optim.<name>(params, lr=lr, **options)``; ``lr: null`` takes the library default."""

    name: str = "adam"
    lr: float | None = None
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.lr is not None and not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a finite number > 0, got {self.lr}")


@dataclass(frozen=True)
class SchedulerConfig:
    """Learning-rate schedule (``torch.optim.lr_scheduler``), stepped once per optimizer step.

    name : ``constant``; ``cosine`` (CosineAnnealingLR over ``train.steps`` down to
        ``min_lr_factor · lr``); ``step`` (StepLR: ×``gamma`` every ``step_size`` steps);
        ``exponential`` (ExponentialLR: ×``gamma`` every step).
    warmup_steps : linear warm-up from ``lr / warmup_steps`` before the schedule (0: none).
    """

    name: Literal["constant", "cosine", "step", "exponential"] = "cosine"
    min_lr_factor: float = 0.05
    step_size: int = 100
    gamma: float = 0.5
    warmup_steps: int = 0

    def __post_init__(self) -> None:
        if not (0 <= self.min_lr_factor <= 1) or not (0 < self.gamma <= 1):
            raise ValueError("min_lr_factor must be in [0, 1] and gamma in (0, 1]")
        if self.step_size < 1 or self.warmup_steps < 0:
            raise ValueError("step_size must be ≥ 1 and warmup_steps ≥ 0")


@dataclass(frozen=True)
class TrainConfig:
    """Loop length and bookkeeping. ``checkpoint_every: 0`` writes only the final checkpoint."""

    steps: int = 300
    log_every: int = 50
    checkpoint_every: int = 100
    threads: int | None = None

    def __post_init__(self) -> None:
        if self.steps < 0 or self.log_every < 1 or self.checkpoint_every < 0:
            raise ValueError("steps must be ≥ 0, log_every ≥ 1 and checkpoint_every ≥ 0")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be ≥ 1 or null, got {self.threads}")


@dataclass(frozen=True)
class RunConfig:
    """The whole run (``configs/train_reconstruct.yaml``)."""

    version: int = 1
    seed: int = 0
    output_dir: str = "runs/train_reconstruct"
    overwrite: bool = False
    data: DataConfig = field(default_factory=DataConfig)
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        if self.version != 1:
            raise ValueError(f"version {self.version} is not supported; this script reads version 1")


#: Keys that may differ between a checkpoint and the run that resumes it (bookkeeping only).
RESUMABLE_CHANGES = ("output_dir", "overwrite", "train.steps", "train.log_every", "train.checkpoint_every",
                     "train.threads")


def _set_path(mapping: dict, dotted: str, value: Any) -> None:
    """Set ``mapping[a][b][c] = value`` for ``dotted = "a.b.c"``, creating sections as needed."""
    keys = dotted.split(".")
    node = mapping
    for i, key in enumerate(keys[:-1]):
        child = node.get(key)
        if child is None:
            child = node[key] = {}
        if not isinstance(child, dict):
            raise ConfigError(f"{'.'.join(keys[: i + 1])} is a value, not a section; cannot set {dotted}")
        node = child
    node[keys[-1]] = value


def load_config(path: Path | None, overrides: Sequence[tuple[str, Any]] = ()) -> RunConfig:
    """Read the YAML config at ``path`` (None: defaults), apply ``(dotted key, value)`` overrides, validate."""
    mapping: dict = {}
    if path is not None:
        if not Path(path).is_file():
            raise ConfigError(f"config file {path} does not exist")
        loaded = yaml.safe_load(Path(path).read_text())
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"{path}: the top level must be a mapping of sections, got {type(loaded).__name__}")
        mapping = loaded or {}
    for key, value in overrides:
        _set_path(mapping, key, value)
    return from_mapping(RunConfig, mapping)


def _flatten(mapping: Mapping, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value and not name.endswith("options"):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def config_differences(saved: Mapping, current: Mapping) -> list[str]:
    """Dotted keys whose values differ between two config mappings, ignoring :data:`RESUMABLE_CHANGES`."""
    a, b = _flatten(saved), _flatten(current)
    return [k for k in sorted(set(a) | set(b)) if k not in RESUMABLE_CHANGES and a.get(k) != b.get(k)]


# -- the problem ---------------------------------------------------------------------------------


@dataclass
class Problem:
    projector: LightFieldProjector
    image: torch.Tensor | np.ndarray  # as read; GradientReconstruction validates it (prepare_image)
    truth: torch.Tensor | None
    depths_um: tuple[float, ...] | None
    source: str


def _gaussian_kernel(sigma: float, dtype: torch.dtype) -> torch.Tensor:
    radius = max(1, int(math.ceil(2.5 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=dtype)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def random_smooth_psf(shape: tuple[int, ...], gen: torch.Generator, dtype: torch.dtype) -> torch.Tensor:
    """A nonnegative, smooth random PSF ``(n_z, n_y, n_x, n_t, n_s)``, blurrier away from the middle depth.

    Each class kernel is uniform noise smoothed by a Gaussian (σ = 1 px) under a Gaussian envelope
    whose width grows with the distance from the middle depth; the mean kernel sum is 1.
    """
    n_z, n_y, n_x, n_t, n_s = shape
    H = torch.rand(shape, generator=gen, dtype=torch.float64)
    k = _gaussian_kernel(1.0, torch.float64)
    flat = H.reshape(-1, 1, n_t, n_s)
    pad = len(k) // 2
    flat = torch.nn.functional.conv2d(torch.nn.functional.pad(flat, (pad, pad, 0, 0), mode="replicate" if n_s > pad else "constant"), k.view(1, 1, 1, -1))
    flat = torch.nn.functional.conv2d(torch.nn.functional.pad(flat, (0, 0, pad, pad), mode="replicate" if n_t > pad else "constant"), k.view(1, 1, -1, 1))
    H = flat.reshape(shape)
    t = torch.arange(n_t, dtype=torch.float64) - n_t // 2
    s = torch.arange(n_s, dtype=torch.float64) - n_s // 2
    r2 = t[:, None] ** 2 + s[None, :] ** 2
    for z in range(n_z):
        width = max(n_t, n_s) / 8.0 * (1.0 + abs(z - (n_z - 1) / 2.0))
        H[z] *= torch.exp(-r2 / (2 * width**2))
    H = H / H.sum(dim=(-2, -1)).mean()
    return H.to(dtype)


def bead_phantom(n_z: int, image_shape: tuple[int, int], beads: int, sigma: float, gen: torch.Generator,
                 dtype: torch.dtype) -> torch.Tensor:
    """A volume ``(n_z, Y, X)`` of ``beads`` Gaussian beads (one plane each, brightness 0.5–1.5)."""
    Y, X = image_shape
    margin = min(3.0, (min(Y, X) - 1) / 2.0)
    yy, xx = torch.meshgrid(torch.arange(Y, dtype=torch.float64), torch.arange(X, dtype=torch.float64), indexing="ij")
    volume = torch.zeros((n_z, Y, X), dtype=torch.float64)
    for _ in range(beads):
        z = int(torch.randint(n_z, (1,), generator=gen))
        cy = margin + float(torch.rand((), generator=gen, dtype=torch.float64)) * (Y - 1 - 2 * margin)
        cx = margin + float(torch.rand((), generator=gen, dtype=torch.float64)) * (X - 1 - 2 * margin)
        brightness = 0.5 + float(torch.rand((), generator=gen, dtype=torch.float64))
        volume[z] += brightness * torch.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * sigma**2))
    return volume.to(dtype)


def synthetic_problem(cfg: SyntheticConfig, seed: int, dtype: torch.dtype) -> Problem:
    """Build the seeded synthetic problem of ``cfg`` (PSF, bead phantom, Poisson image)."""
    gen = torch.Generator().manual_seed(seed)
    kind = cfg.psf
    depths: tuple[float, ...] | None = None
    if kind in ("auto", "simulate"):
        try:
            from lfdeconv.simulate import simulate_psf
        except ImportError as exc:
            if kind == "simulate":
                raise ConfigError(f"synthetic.psf: 'simulate' needs lfdeconv.simulate ({exc}); use 'random'") from exc
            kind = "random"
    if kind in ("auto", "simulate"):
        sim = simulate_psf(cfg.optics, list(cfg.depths_um), dtype=torch.float64)
        H = (sim.H / sim.H.sum(dim=(-2, -1)).mean()).to(dtype)
        depths = tuple(float(d) for d in cfg.depths_um)
        source = f"synthetic: simulated PSF (preset {cfg.optics!r}, depths {list(depths)} um) {tuple(H.shape)}"
    else:
        H = random_smooth_psf(cfg.psf_shape, gen, dtype)
        source = f"synthetic: random smooth PSF {tuple(H.shape)}"
    projector = LightFieldProjector(H, background=cfg.background)
    truth = bead_phantom(H.shape[0], cfg.image_shape, cfg.beads, cfg.bead_sigma_px, gen, dtype)
    with torch.no_grad():
        truth = truth * (cfg.photons / float(projector.forward_project(truth).sum()))
        expected = projector(truth)
    image = torch.poisson(expected.to(torch.float64), generator=gen).to(dtype)
    return Problem(projector, image, truth, depths, source + f", {cfg.beads} beads, Poisson noise")


def file_problem(cfg: DataConfig, dtype: torch.dtype) -> Problem:
    """Read the PSF and image files of ``cfg``."""
    from lfdeconv.io import read_image, read_psf

    H, info = read_psf(cfg.psf)
    image, _ = read_image(cfg.image)
    if image.ndim != 2:
        raise ConfigError(f"data.image: {cfg.image} holds shape {image.shape}; give one image (Y, X)")
    projector = LightFieldProjector(torch.as_tensor(np.asarray(H)).to(dtype), background=cfg.background or None)
    return Problem(projector, image, None, info.depths_um, f"files: PSF {cfg.psf}, image {cfg.image}")


def build_problem(cfg: RunConfig) -> Problem:
    dtype = getattr(torch, cfg.data.dtype)
    if cfg.data.psf is not None:
        return file_problem(cfg.data, dtype)
    return synthetic_problem(cfg.synthetic, cfg.seed, dtype)


def data_fingerprint(image: torch.Tensor | np.ndarray) -> str:
    """SHA-1 of the image's shape, dtype and bytes (to check that a resumed run has the same data)."""
    array = np.ascontiguousarray(image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else image)
    digest = hashlib.sha1(f"{array.shape} {array.dtype}".encode())
    digest.update(array.tobytes())
    return digest.hexdigest()


# -- training pieces -----------------------------------------------------------------------------


def build_scheduler(cfg: SchedulerConfig, optimizer: torch.optim.Optimizer, steps: int) -> torch.optim.lr_scheduler.LRScheduler:
    """The schedule of ``cfg`` over ``steps`` optimizer steps (a torch LRScheduler)."""
    sched = torch.optim.lr_scheduler
    base_lr = float(optimizer.param_groups[0]["lr"])
    main_steps = max(1, steps - cfg.warmup_steps)
    if cfg.name == "constant":
        main = sched.LambdaLR(optimizer, lambda _: 1.0)
    elif cfg.name == "cosine":
        main = sched.CosineAnnealingLR(optimizer, T_max=main_steps, eta_min=cfg.min_lr_factor * base_lr)
    elif cfg.name == "step":
        main = sched.StepLR(optimizer, step_size=cfg.step_size, gamma=cfg.gamma)
    else:
        main = sched.ExponentialLR(optimizer, gamma=cfg.gamma)
    if cfg.warmup_steps == 0:
        return main
    warm = sched.LinearLR(optimizer, start_factor=1.0 / cfg.warmup_steps, total_iters=cfg.warmup_steps)
    return sched.SequentialLR(optimizer, [warm, main], milestones=[cfg.warmup_steps])


def rng_state() -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` with ``torch.save`` atomically (a crash never leaves half a checkpoint)."""
    from lfdeconv.io import atomic_path

    with atomic_path(path, overwrite=True) as tmp:
        torch.save(payload, tmp)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint file, or ``<dir>/checkpoints/last.pt`` when ``path`` is an output folder."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoints" / "last.pt"
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}; give a .pt file or an output folder with checkpoints/last.pt")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict) or ckpt.get("format") != "lfdeconv.train_reconstruct":
        raise ValueError(f"{path} is not a checkpoint of scripts/train_reconstruct.py")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path} has checkpoint version {ckpt.get('version')}; this script reads {CHECKPOINT_VERSION}")
    return ckpt


def write_tiff(path: Path, volume: torch.Tensor, depths_um: Sequence[float] | None, metadata: dict, overwrite: bool) -> None:
    """The volume as an ImageJ TIFF, axes ZYX, float32 (:func:`lfdeconv.io.write_volume`, atomic)."""
    from lfdeconv.io import write_volume

    write_volume(path, volume.detach().cpu(), depths_um=depths_um, metadata=metadata, overwrite=overwrite)


# -- main ----------------------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="Details: see the module docstring.")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help=f"YAML config (default {DEFAULT_CONFIG.relative_to(REPO)})")
    p.add_argument("--no-config", action="store_true", help="start from the built-in defaults, not a YAML file")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, e.g. --set scheduler.name=step (VALUE is YAML)")
    flags = p.add_argument_group("shortcuts for common keys (override the config)")
    flags.add_argument("--seed", type=int)
    flags.add_argument("--steps", type=int, help="train.steps")
    flags.add_argument("--lr", type=float, help="optimizer.lr")
    flags.add_argument("--optimizer", help="optimizer.name (adam, lbfgs, sgd, ...)")
    flags.add_argument("--scheduler", help="scheduler.name (constant, cosine, step, exponential)")
    flags.add_argument("--loss", help="model.loss (poisson, least_squares)")
    flags.add_argument("--nonnegativity", help="model.nonnegativity (softplus, exp, square, clamp)")
    flags.add_argument("--tv", type=float, help="model.regularizer.tv")
    flags.add_argument("--l1", type=float, help="model.regularizer.l1")
    flags.add_argument("--log-every", type=int, help="train.log_every")
    flags.add_argument("--checkpoint-every", type=int, help="train.checkpoint_every")
    flags.add_argument("--output-dir", help="output_dir")
    flags.add_argument("--psf", help="data.psf (a PSF file)")
    flags.add_argument("--image", help="data.image (a light-field image TIFF)")
    flags.add_argument("--background", type=float, help="data.background (counts per pixel)")
    flags.add_argument("--overwrite", action="store_true", default=None, help="replace existing outputs")
    p.add_argument("--resume", type=Path, help="continue from a checkpoint (.pt) or an output folder's last checkpoint")
    p.add_argument("--stop-after", type=int, metavar="N",
                   help="stop after step N of train.steps, writing a checkpoint (the schedule still spans train.steps)")
    return p.parse_args(argv)


_FLAG_KEYS = {
    "seed": "seed", "steps": "train.steps", "lr": "optimizer.lr", "optimizer": "optimizer.name",
    "scheduler": "scheduler.name", "loss": "model.loss", "nonnegativity": "model.nonnegativity",
    "tv": "model.regularizer.tv", "l1": "model.regularizer.l1", "log_every": "train.log_every",
    "checkpoint_every": "train.checkpoint_every", "output_dir": "output_dir", "psf": "data.psf",
    "image": "data.image", "background": "data.background", "overwrite": "overwrite",
}


def overrides_from_args(args: argparse.Namespace) -> list[tuple[str, Any]]:
    """``(dotted key, value)`` pairs: ``--set`` items first, then the shortcut flags."""
    pairs: list[tuple[str, Any]] = []
    for item in args.set:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. --set optimizer.lr=0.1")
        pairs.append((key.strip(), yaml.safe_load(text)))
    for attr, key in _FLAG_KEYS.items():
        value = getattr(args, attr)
        if value is not None:
            pairs.append((key, value))
    return pairs


def run(cfg: RunConfig, resume: Path | None = None, stop_after: int | None = None) -> dict[str, Any]:
    """Run (or resume) the reconstruction of ``cfg``; returns the summary written to history.json.

    Seeds the global RNGs from ``cfg.seed``; torch's thread count and deterministic mode are set
    for the run and put back afterwards.
    """
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    try:
        if cfg.train.threads is not None:
            torch.set_num_threads(cfg.train.threads)
        torch.use_deterministic_algorithms(True)
        return _run(cfg, resume, stop_after)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)


def _run(cfg: RunConfig, resume: Path | None, stop_after: int | None) -> dict[str, Any]:
    out = Path(cfg.output_dir)
    tiff_path = out / "reconstruction.tif"
    if tiff_path.exists() and not cfg.overwrite:
        raise FileExistsError(f"{tiff_path} already exists; pass --overwrite or choose another --output-dir")
    ckpt = load_checkpoint(resume) if resume is not None else None
    if ckpt is not None:
        diffs = config_differences(ckpt["config"], to_mapping(cfg))
        if diffs:
            saved, now = _flatten(ckpt["config"]), _flatten(to_mapping(cfg))
            k = diffs[0]
            raise ConfigError(f"{k}: the checkpoint was made with {saved.get(k)!r} but this run has {now.get(k)!r}; "
                              f"resume with the checkpoint's settings (differing keys: {diffs})")
    seed_everything(cfg.seed)
    problem = build_problem(cfg)
    fingerprint = data_fingerprint(problem.image)
    if ckpt is not None and ckpt["data_fingerprint"] != fingerprint:
        raise ValueError("the data differ from those the checkpoint was fitted to (fingerprint mismatch); "
                         "resume with the same PSF, image and seed")
    model = GradientReconstruction(
        problem.projector, problem.image, loss=cfg.model.loss, nonnegativity=cfg.model.nonnegativity,
        regularizer=cfg.model.regularizer, intensity_floor=cfg.model.intensity_floor,
        clamp_negative=cfg.data.clamp_negative,
    )
    optimizer = make_optimizer(cfg.optimizer.name, list(model.parameters()), cfg.optimizer.lr, **cfg.optimizer.options)
    scheduler = build_scheduler(cfg.scheduler, optimizer, cfg.train.steps)
    history: dict[str, list[float]] = {"loss": [], "data_term": [], "lr": []}
    start = 0
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        history = {k: list(v) for k, v in ckpt["history"].items()}
        start = int(ckpt["step"])
        set_rng_state(ckpt["rng"])
        print(f"resumed from {resume} at step {start}", flush=True)
    end = cfg.train.steps if stop_after is None else min(cfg.train.steps, stop_after)
    print(f"problem: {problem.source}; image {tuple(problem.image.shape)}, {float(problem.image.sum()):.4g} counts", flush=True)
    print(f"model: {model.extra_repr()}; optimizer {type(optimizer).__name__} lr {optimizer.param_groups[0]['lr']:g}, "
          f"scheduler {cfg.scheduler.name}; steps {start}..{end} of {cfg.train.steps}", flush=True)
    for note in model.notes:
        print(f"note: {note}", flush=True)

    def checkpoint(step: int) -> Path:
        payload = {
            "format": "lfdeconv.train_reconstruct", "version": CHECKPOINT_VERSION, "step": step,
            "model": model.state_dict(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "rng": rng_state(), "history": history, "config": to_mapping(cfg), "data_fingerprint": fingerprint,
        }
        path = out / "checkpoints" / f"step_{step:06d}.pt"
        save_checkpoint(path, payload)
        save_checkpoint(out / "checkpoints" / "last.pt", payload)
        return path

    t0 = time.perf_counter()
    for step in range(start, end):
        lr = float(optimizer.param_groups[0]["lr"])
        try:
            obj = model.step(optimizer)
        except NonFiniteError as exc:
            raise NonFiniteError(f"step {step + 1}: {exc} Last checkpoint: {out / 'checkpoints' / 'last.pt'}"
                                 if (out / "checkpoints" / "last.pt").exists() else f"step {step + 1}: {exc}") from None
        scheduler.step()
        history["loss"].append(float(obj.total))
        history["data_term"].append(float(obj.data.sum()))
        history["lr"].append(lr)
        done = step + 1
        if done % cfg.train.log_every == 0 or done == end:
            line = f"step {done:6d}/{cfg.train.steps}  loss {float(obj.total):.6e}  data {float(obj.data.sum()):.6e}  lr {lr:.3e}"
            if problem.truth is not None:
                with torch.no_grad():
                    err = float(torch.linalg.vector_norm(model.volume() - problem.truth) / torch.linalg.vector_norm(problem.truth))
                line += f"  rel_err {err:.4f}"
            print(line + f"  {time.perf_counter() - t0:.2f}s", flush=True)
        if cfg.train.checkpoint_every and done % cfg.train.checkpoint_every == 0 and done != end:
            checkpoint(done)
    last = checkpoint(end)
    seconds = time.perf_counter() - t0
    if end < cfg.train.steps:
        print(f"stopped after step {end} of {cfg.train.steps}; checkpoint {last}; continue with --resume {last}", flush=True)
        return {"stopped_after": end, "checkpoint": str(last)}
    with torch.no_grad():
        final = model.objective()
        volume = model.volume().detach()
    summary: dict[str, Any] = {
        "steps": cfg.train.steps, "final_loss": float(final.total), "seconds_this_run": seconds,
        "source": problem.source, "notes": model.notes, "input_dtype": model.input_dtype,
        "compute_dtype": str(model.compute_dtype).replace("torch.", ""), **history,
    }
    if problem.truth is not None:
        summary["relative_error_to_truth"] = float(torch.linalg.vector_norm(volume - problem.truth)
                                                   / torch.linalg.vector_norm(problem.truth))
    meta = {"method": "gradient", "steps": cfg.train.steps, "final_loss": summary["final_loss"], "seed": cfg.seed,
            "loss": cfg.model.loss, "nonnegativity": cfg.model.nonnegativity, "optimizer": cfg.optimizer.name}
    out.mkdir(parents=True, exist_ok=True)
    write_tiff(tiff_path, volume, problem.depths_um, meta, cfg.overwrite)
    if problem.truth is not None:
        from lfdeconv.io import write_image

        write_tiff(out / "truth.tif", problem.truth, problem.depths_um, {"synthetic": "truth"}, overwrite=True)
        write_image(out / "image.tif", problem.image.cpu().numpy().astype(np.float32), overwrite=True)
    (out / "history.json").write_text(json.dumps(summary, indent=1))
    (out / "config.yaml").write_text(yaml.safe_dump(to_mapping(cfg), sort_keys=False))
    print(f"final loss {summary['final_loss']:.6e}; wrote {tiff_path} ({seconds:.2f}s)", flush=True)
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        cfg = load_config(None if args.no_config else args.config, overrides_from_args(args))
        run(cfg, resume=args.resume, stop_after=args.stop_after)
    except (ConfigError, FileExistsError, FileNotFoundError, ValueError, NonFiniteError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
