"""An on-disk cache of simulated PSFs, keyed by everything that determines ``H``.

:func:`cached_simulate_psf` looks a simulation up before running it and stores what it ran. The key
is a SHA-256 of a canonical record of the optics (every field of :class:`OpticsParams`), the
depths (exact float values), every argument of :func:`simulate_psf` (defaults filled in, so an
explicit default and an omitted one agree) and :data:`SIMULATOR_VERSION`; any change of any of
them is a different entry. Bump :data:`SIMULATOR_VERSION` with every change of the physics or
the numerics, so that no PSF of an older simulator is ever read back.

Location: ``$LFDECONV_CACHE_DIR``, else ``$XDG_CACHE_HOME/lfdeconv/psf``, else
``~/.cache/lfdeconv/psf``. An entry is one uncompressed ``.npz`` (``H`` and the energy
bookkeeping, plus a JSON record with the key's inputs, the shapes and a CRC-32 of every array),
written to a temporary file and renamed into place (:func:`lfdeconv.io.atomic.atomic_path`), so
a reader never sees half an entry. An entry that cannot be read, whose record does not match its
key, or whose checksums or sizes do not match is reported with a warning, removed and simulated
again; it is never trusted. A cache folder that cannot be created or written only warns.
"""
from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import os
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, Union

import numpy as np
import torch

from lfdeconv.simulate.params import OpticsParams, load_optics
from lfdeconv.simulate.psf import SimulatedPSF, simulate_psf

#: Version of the simulator's physics and numerics; part of every key. Bump it with any change
#: that alters H (even at rounding level), so entries of an older simulator are never read.
SIMULATOR_VERSION = "2026.12.16-2"

#: Arguments of :func:`simulate_psf` that do not change H and are left out of the key.
_NOT_IN_KEY = ("optics", "depths_um", "device")
_SIGNATURE = inspect.signature(simulate_psf)
_ARRAYS = ("H", "collected_fraction", "cropped_energy", "truncated_energy", "clamped_energy")


def cache_dir() -> Path:
    """The cache folder: ``$LFDECONV_CACHE_DIR``, ``$XDG_CACHE_HOME/lfdeconv/psf`` or ``~/.cache/lfdeconv/psf``."""
    explicit = os.environ.get("LFDECONV_CACHE_DIR")
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "lfdeconv" / "psf"


def _canonical(value: Any) -> Any:
    """A JSON-able, order-stable form of an argument value (floats kept exactly via ``repr``)."""
    if isinstance(value, torch.dtype):
        return str(value)
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        return {"float": repr(value)}
    if isinstance(value, (tuple, list)):
        return [_canonical(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, torch.Tensor):
        raise TypeError("a tensor argument (overrides) is not cached")
    raise TypeError(f"cannot key a {type(value).__name__} argument")


def key_record(optics: OpticsParams, depths_um: Sequence[float], **options: Any) -> dict[str, Any]:
    """The record hashed into the key: version, every optics field, the depths and every option.

    ``options`` are :func:`simulate_psf`'s keyword arguments; omitted ones take their defaults.
    Raises ``TypeError`` for arguments that cannot be keyed (tensors in ``overrides``).
    """
    bound = _SIGNATURE.bind(optics, list(depths_um), **options)
    bound.apply_defaults()
    args = {k: v for k, v in bound.arguments.items() if k not in _NOT_IN_KEY}
    if args.get("overrides"):
        raise TypeError("overrides (tensors for gradients) are not cached")
    args["dtype"] = _dtype(args["dtype"])
    return {
        "simulator_version": SIMULATOR_VERSION,
        "optics": _canonical(dataclasses.asdict(optics)),
        "depths_um": [repr(float(z)) for z in depths_um],
        "options": _canonical(args),
    }


def cache_key(optics: OpticsParams, depths_um: Sequence[float], **options: Any) -> str:
    """SHA-256 (hex) of :func:`key_record`."""
    text = json.dumps(key_record(optics, depths_um, **options), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _dtype(value: Any) -> torch.dtype:
    if isinstance(value, str):
        value = getattr(torch, value.removeprefix("torch."), None)
    if value not in (torch.float32, torch.float64):
        raise ValueError(f"dtype: {value!r} must be float32 or float64")
    return value


def _crc(array: np.ndarray) -> int:
    return zlib.crc32(memoryview(np.ascontiguousarray(array)).cast("B"))


@dataclass(frozen=True)
class CachedPSF:
    """The outcome of :func:`cached_simulate_psf`.

    psf : the simulated (or cached) PSF.
    path : the cache entry read or written (None when the cache was off or could not be written).
    hit : whether it came from the cache.
    note : why the cache was not used or not written (empty when it was).
    """

    psf: SimulatedPSF
    path: Path | None
    hit: bool
    note: str = ""

    def describe(self) -> str:
        """A line for the run log."""
        if self.hit:
            return f"PSF from cache {self.path}"
        if self.path is not None:
            return f"simulated (cached at {self.path})"
        return "simulated (not cached" + (f": {self.note}" if self.note else "") + ")"


def _entry_path(folder: Path, key: str) -> Path:
    return folder / f"psf-{key[:32]}.npz"


def _read(path: Path, key: str, optics: OpticsParams) -> SimulatedPSF:
    """Read and verify an entry; raises ``ValueError`` (or an I/O error) when it is not trustworthy."""
    with np.load(path, allow_pickle=False) as data:
        record = json.loads(str(data["record"][()]))
        if record.get("key") != key:
            raise ValueError("its key does not match its name")
        arrays = {}
        for name in _ARRAYS:
            a = data[name]
            info = record["arrays"][name]
            if list(a.shape) != info["shape"] or str(a.dtype) != info["dtype"] or _crc(a) != info["crc32"]:
                raise ValueError(f"{name} does not match its recorded shape, dtype or checksum")
            arrays[name] = torch.from_numpy(a)
    meta = record["psf"]
    return SimulatedPSF(
        H=arrays["H"], depths_um=tuple(meta["depths_um"]), supports=tuple(tuple(s) for s in meta["supports"]),
        collected_fraction=arrays["collected_fraction"], collected_fraction_theory=meta["collected_fraction_theory"],
        cropped_energy=arrays["cropped_energy"], truncated_energy=arrays["truncated_energy"],
        clamped_energy=arrays["clamped_energy"], pixel_um=tuple(meta["pixel_um"]), period=tuple(meta["period"]),
        lenslet_centre_px=tuple(meta["lenslet_centre_px"]), oversampling=meta["oversampling"], grid=meta["grid"],
        computed_classes=meta["computed_classes"], optics=optics,
        voxels_per_lenslet=None if meta["voxels_per_lenslet"] is None else tuple(meta["voxels_per_lenslet"]))


def _write(path: Path, key: str, record: dict, psf: SimulatedPSF) -> None:
    from lfdeconv.io.atomic import atomic_path

    arrays = {name: getattr(psf, name).detach().cpu().contiguous().numpy() for name in _ARRAYS}
    meta = {
        "depths_um": list(psf.depths_um), "supports": [list(s) for s in psf.supports],
        "collected_fraction_theory": psf.collected_fraction_theory, "pixel_um": list(psf.pixel_um),
        "period": list(psf.period), "lenslet_centre_px": list(psf.lenslet_centre_px),
        "oversampling": psf.oversampling, "grid": psf.grid, "computed_classes": psf.computed_classes,
        "voxels_per_lenslet": None if psf.voxels_per_lenslet is None else list(psf.voxels_per_lenslet),
    }
    full = {"key": key, "inputs": record, "psf": meta,
            "arrays": {n: {"shape": list(a.shape), "dtype": str(a.dtype), "crc32": _crc(a)} for n, a in arrays.items()}}
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, overwrite=True) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, record=np.array(json.dumps(full)), **arrays)
            fh.flush()
            os.fsync(fh.fileno())


def cached_simulate_psf(
    optics: Union[OpticsParams, str, Mapping[str, Any]],
    depths_um: Sequence[float],
    *,
    cache: bool = True,
    folder: str | os.PathLike | None = None,
    on_depth: Callable[[int, int], None] | None = None,
    **options: Any,
) -> CachedPSF:
    """:func:`simulate_psf` through the on-disk cache.

    Parameters
    ----------
    optics, depths_um, options : as for :func:`simulate_psf` (``dtype`` may also be ``"float32"``
        or ``"float64"``).
    cache : False simulates without reading or writing the cache.
    folder : the cache folder (default :func:`cache_dir`).
    on_depth : passed to :func:`simulate_psf` (``on_depth(done, total)`` after each depth); not part of the key.

    Returns
    -------
    CachedPSF : the PSF, the entry's path and whether it was a hit (:meth:`CachedPSF.describe`
    gives the run log's line).
    """
    optics = load_optics(optics)
    depths = [float(z) for z in depths_um]
    if "dtype" in options:
        options["dtype"] = _dtype(options["dtype"])
    if not cache:
        return CachedPSF(simulate_psf(optics, depths, on_depth=on_depth, **options), None, False, "psf.simulate.cache is off")
    try:
        record = key_record(optics, depths, **options)
    except TypeError as exc:
        if "not cached" not in str(exc) and "cannot key" not in str(exc):
            raise
        return CachedPSF(simulate_psf(optics, depths, on_depth=on_depth, **options), None, False, str(exc))
    key = hashlib.sha256(json.dumps(record, sort_keys=True, separators=(",", ":")).encode("utf-8")).hexdigest()
    root = Path(folder).expanduser() if folder is not None else cache_dir()
    path = _entry_path(root, key)
    if path.is_file():
        try:
            return CachedPSF(_read(path, key, optics), path, True)
        except Exception as exc:  # noqa: BLE001 - any unreadable entry is re-simulated, never trusted
            warnings.warn(f"PSF cache entry {path} is corrupt or truncated ({type(exc).__name__}: {exc}); "
                          f"simulating again and replacing it", stacklevel=2)
            try:
                path.unlink()
            except OSError:
                pass
    psf = simulate_psf(optics, depths, on_depth=on_depth, **options)
    try:
        _write(path, key, record, psf)
    except OSError as exc:
        note = f"could not write {path}: {exc.strerror or exc}"
        warnings.warn(f"PSF cache: {note}; the PSF is used without caching (set LFDECONV_CACHE_DIR to a "
                      f"writable folder, or psf.simulate.cache: false)", stacklevel=2)
        return CachedPSF(psf, None, False, note)
    return CachedPSF(psf, path, False)
