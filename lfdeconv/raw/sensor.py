"""From a raw light-field camera frame to the data the model needs.

A real frame has a lenslet pitch that is not a whole number of pixels, a small rotation and an
arbitrary offset (:mod:`lfdeconv.raw.lattice_fit` measures them, :mod:`lfdeconv.raw.rectification` removes them). What is left for the
model is in this module:

* :func:`rectified_optics` — the optics of the *rectified* sensor: the effective pixel is
  ``pitch_um / N`` for ``N`` pixels per lenslet, so the simulated PSF follows the resampling.
* :func:`periodic_white_model` — what the model predicts for a white (uniform) sample, one period:
  the per-pixel "sensitivity" of the optics alone.
* :func:`sensor_gain` — the measured white image divided by that prediction: the part of the
  pixel sensitivity the wave-optics model does not know (vignetting, fill factor, lenslet
  apodization, pixel response). It enters the model as ``f = gain · (H g) + b``.
* :func:`estimate_background` — a constant camera offset ``b`` estimated from the frame itself,
  for cameras whose dark frame does not match the recording.
* :func:`check_dark`, :func:`check_saturation` — warnings for a dark frame brighter than many of
  the frame's pixels, and for integer frames with pixels at their dtype's maximum.

Images are ``(y, x)`` numpy arrays, stacks ``(t, y, x)``; intensities are in camera units (ADU).
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

if TYPE_CHECKING:
    from lfdeconv.config import RawDataConfig
    from lfdeconv.raw.lattice import LensletLattice
    from lfdeconv.raw.rectification import Rectification
    from lfdeconv.simulate.params import OpticsParams

__all__ = ["rectified_optics", "rectified_shape", "periodic_white_model", "sensor_gain", "estimate_background",
           "DARK_ABOVE_SHARE", "dark_above_share", "check_dark", "saturated_share", "check_saturation",
           "RawPreparation", "given_lattice", "prepare_raw", "raw_lattice", "rectify_frame"]


def rectified_optics(camera_optics: "str | os.PathLike | Mapping[str, Any] | OpticsParams",
                     pixels_per_lenslet: int) -> "OpticsParams":
    """Optics of the rectified sensor: ``pixels_per_lenslet`` effective pixels per lenslet pitch.

    Parameters
    ----------
    camera_optics : the camera's optics: a preset name, a YAML file, a mapping or an
        :class:`lfdeconv.simulate.OpticsParams`. Its ``pixel_um`` and relay may give a non-whole
        number of pixels per lenslet (that is what rectification removes), so it is read before
        validation.
    pixels_per_lenslet : ``N``, pixels per pitch after rectification (along x for a hex grid).

    Returns
    -------
    Validated ``OpticsParams`` with ``pixel_um = pitch_um / N`` and ``relay_magnification = 1``.
    """
    import dataclasses

    from lfdeconv.config.schema import from_mapping
    from lfdeconv.simulate.params import OpticsParams, optics_mapping

    n = int(pixels_per_lenslet)
    if n != pixels_per_lenslet or n < 2:
        raise ValueError(f"pixels_per_lenslet: a whole number >= 2, got {pixels_per_lenslet!r}")
    if isinstance(camera_optics, OpticsParams):
        mapping = {f.name: getattr(camera_optics, f.name) for f in dataclasses.fields(camera_optics)}
    else:
        mapping = optics_mapping(camera_optics)
    if "pitch_um" not in mapping:
        raise ValueError("optics: pitch_um (the lenslet pitch in µm) is needed to rectify a raw frame")
    mapping.update(pixel_um=float(mapping["pitch_um"]) / n, relay_magnification=1.0)
    return from_mapping(OpticsParams, mapping, where="optics")


def _fold(values: np.ndarray, start: int, period: int, axis: int) -> np.ndarray:
    """Sum ``values`` along ``axis`` into ``period`` bins, element ``k`` going to ``(start + k) mod period``."""
    n = values.shape[axis]
    idx = (start + np.arange(n)) % period
    out_shape = list(values.shape)
    out_shape[axis] = period
    out = np.zeros(out_shape, dtype=np.float64)
    np.add.at(out, (slice(None),) * axis + (idx,), values)
    return out


def periodic_white_model(H: Any, lenslet_period: tuple[int, int] | None = None) -> np.ndarray:
    """The image of a uniform unit volume over ``H``'s depths, for one lenslet period.

    For an unbounded uniform volume ``g = 1`` the forward model gives a periodic image;
    pixel ``(Y, X)`` receives ``Σ_z Σ_{voxels} H[z, y mod n_y, x mod n_x, Y − y + c_t, X − x + c_s]``,
    which depends only on ``(Y mod n_y, X mod n_x)``.

    Parameters
    ----------
    H : PSF ``(n_z, n_y, n_x, n_t, n_s)`` (tensor or array).
    lenslet_period : ``(N_y, N_x)`` pixels per lenslet when ``H`` is on a coarser voxel grid (its
        classes are then the voxels per lenslet, each anchored at pixel ``o(m)``;
        :mod:`lfdeconv.core.voxel_grid`). ``None``: one voxel per pixel.

    Returns
    -------
    ``(N_y, N_x)`` float64 array: the predicted white image of one period (image units per unit
    voxel value, summed over depths).
    """
    if hasattr(H, "detach"):
        H = H.detach().cpu().numpy()
    H = np.asarray(H)
    if H.ndim != 5:
        raise ValueError(f"H: expected (n_z, n_y, n_x, n_t, n_s), got shape {H.shape}")
    from lfdeconv.core.voxel_grid import voxel_grid

    _, n_y, n_x, n_t, n_s = H.shape
    grid = voxel_grid(lenslet_period if lenslet_period is not None else (n_y, n_x), (n_y, n_x))
    o_y, o_x = grid.y.voxel_anchors(), grid.x.voxel_anchors()  # o(m) = m on one grid
    N_y, N_x = grid.period
    per_class = H.sum(axis=0, dtype=np.float64)  # (n_y, n_x, n_t, n_s)
    out = np.zeros((N_y, N_x))
    for cy in range(n_y):
        rows = _fold(per_class[cy], int(o_y[cy]) - n_t // 2, N_y, axis=1)  # (n_x, N_y, n_s)
        for cx in range(n_x):
            out += _fold(rows[cx], int(o_x[cx]) - n_s // 2, N_x, axis=1)
    return out


def sensor_gain(white: np.ndarray, H: Any, *, background: float | np.ndarray = 0.0,
                lit_fraction: float = 0.05, lenslet_period: tuple[int, int] | None = None) -> np.ndarray:
    """Per-pixel gain: the rectified white image over the model's white image, mean 1.

    Parameters
    ----------
    white : ``(Y, X)`` rectified white (radiometry) image with the lattice at index 0, in ADU.
    H : the PSF the reconstruction uses ``(n_z, n_y, n_x, n_t, n_s)``; its period must divide
        nothing in particular, the model is tiled over the image. A list: the PSFs of a depth-adaptive
        grid's groups (:mod:`lfdeconv.projector.adaptive`), on ``lenslet_period``; their white models
        add, each for the same uniform density (times its voxel cell's area ``N_y N_x / (s_y s_x)`` pixels).
    background : camera offset of the white image (subtracted; a number or a ``(Y, X)`` image).
    lit_fraction : pixels whose model white is below this fraction of its maximum are given gain 0
        (the model says no light reaches them; the measured value there is noise or stray light).
    lenslet_period : pixels per lenslet for a PSF on a coarser voxel grid (see :func:`periodic_white_model`).

    Returns
    -------
    ``(Y, X)`` float64 gain, ≥ 0, with mean 1 over the pixels with gain > 0.
    """
    white = np.asarray(white, dtype=np.float64)
    if white.ndim != 2:
        raise ValueError(f"white: expected one rectified image (y, x), got shape {white.shape}")
    if isinstance(H, (list, tuple)):
        model = sum(periodic_white_model(h, lenslet_period) * (lenslet_period[0] * lenslet_period[1])
                    / (h.shape[1] * h.shape[2]) for h in H)
    else:
        model = periodic_white_model(H, lenslet_period)
    n_y, n_x = model.shape
    Y, X = white.shape
    tiled = np.tile(model, (-(-Y // n_y), -(-X // n_x)))[:Y, :X]
    signal = white - background
    if not np.isfinite(signal).all():
        raise ValueError("white: holds NaN or Inf")
    if float(signal.max(initial=0.0)) <= 0:
        raise ValueError(f"white: no signal above the background ({float(np.max(white)):g} ≤ {np.max(background):g})")
    lit = tiled > lit_fraction * tiled.max()
    gain = np.zeros_like(signal)
    gain[lit] = np.clip(signal[lit], 0.0, None) / tiled[lit]
    mean = gain[lit].mean()
    if not mean > 0:
        raise ValueError("white: no light where the model expects it; is it the white image of this lattice?")
    return gain / mean


def estimate_background(frames: np.ndarray, percentile: float = 0.5) -> float:
    """A constant camera offset estimated from the frame(s): a low percentile of the values.

    For a sample that does not fill every pixel, the darkest pixels see the camera offset plus
    little light; a low percentile is a robust, slightly high estimate of the offset (it includes
    the out-of-focus haze, which the model cannot explain from the modelled depths anyway).

    Parameters
    ----------
    frames : ``(y, x)`` or ``(t, y, x)`` raw values (ADU), not dark-subtracted.
    percentile : the percentile (0–100) used, over all pixels of all frames.
    """
    arr = np.asarray(frames, dtype=np.float64)
    if arr.size == 0:
        raise ValueError("estimate_background: empty data")
    if not 0 <= percentile < 50:
        raise ValueError(f"percentile: between 0 and 50, got {percentile!r}")
    finite = arr[np.isfinite(arr)]
    if finite.size == 0:
        raise ValueError("estimate_background: the data hold no finite value")
    return float(np.percentile(finite, percentile))


#: A dark frame brighter than more than this share of a frame's pixels does not match the frame.
DARK_ABOVE_SHARE = 0.05


def dark_above_share(frame: np.ndarray, dark: float | np.ndarray) -> float:
    """The share (0–1) of the frame's finite pixels darker than the dark frame (pixel by pixel, or a number).

    ``frame`` is ``(y, x)`` (ADU); ``dark`` a number or an image of the frame's shape. A dark frame
    of the same camera, gain and exposure lies below nearly every pixel (the sea urchin's: 0.0001 %
    of them); napari-LF's vesicle dark frame, which belongs to another recording, lies above 11.5 %.
    """
    frame = np.asarray(frame, dtype=np.float64)
    dark_arr = np.asarray(dark, dtype=np.float64)
    finite = np.isfinite(frame) & np.isfinite(dark_arr)
    n = int(np.count_nonzero(finite))
    return float(np.count_nonzero((frame < dark_arr) & finite)) / n if n else 0.0


def check_dark(frame: np.ndarray, dark: float | np.ndarray, what: str) -> float:
    """Warn when the dark frame ``what`` is brighter than more than :data:`DARK_ABOVE_SHARE` of ``frame``'s pixels.

    Such a dark frame, subtracted or modelled as the background, pushes those pixels below zero:
    it was probably taken with another gain, exposure or camera. Returns the share (0–1).
    """
    share = dark_above_share(frame, dark)
    if share > DARK_ABOVE_SHARE:
        warnings.warn(f"{what} is brighter than {100 * share:.3g} % of the frame's pixels (a matching dark frame is "
                      "below nearly all of them); it may belong to another recording, gain or exposure: check it, "
                      "or leave it out and set scene.background: auto to estimate the offset from the frame",
                      UserWarning, stacklevel=2)
    return share


def saturated_share(frame: np.ndarray) -> float:
    """The share (0–1) of an integer frame's pixels at its dtype's maximum (255 for uint8, 65535 for uint16); 0 for floats."""
    frame = np.asarray(frame)
    if frame.dtype.kind not in "ui" or frame.size == 0:
        return 0.0
    return float(np.count_nonzero(frame == np.iinfo(frame.dtype).max)) / frame.size


def check_saturation(frame: np.ndarray, what: str) -> float:
    """Warn when pixels of the integer frame ``what`` sit at the dtype's maximum (saturated); returns the share (0–1).

    A saturated pixel records less light than arrived, which the model cannot explain: the
    reconstruction is too dark around bright structures there.
    """
    share = saturated_share(frame)
    if share > 0:
        top = np.iinfo(np.asarray(frame).dtype).max
        count = int(round(share * np.asarray(frame).size))
        warnings.warn(f"{what}: {count} pixel(s) ({100 * share:.3g} % of the frame) are at {top}, the most a "
                      f"{np.asarray(frame).dtype} pixel holds, so they are probably saturated; record with a shorter "
                      "exposure or a lower gain, or expect those regions to be too dark", UserWarning, stacklevel=2)
    return share


# ---------------------------------------------------------------------------------------------
# the raw-frame steps of a run (``data.raw`` in a run config)


@dataclass
class RawPreparation:
    """The lattice of a raw recording and everything rectified with it (what :func:`prepare_raw` returns).

    lattice : the lenslet lattice in raw pixels. source : where it came from (for the log).
    plan : the rectification (output shape, first lenslet). white : rectified white image (ADU) or None.
    dark : the camera bias, rectified (a number or a ``(Y, X)`` image), or None.
    """

    lattice: "LensletLattice"
    source: str
    plan: "Rectification"
    white: np.ndarray | None
    dark: float | np.ndarray | None

    @property
    def measured(self) -> bool:
        """Whether ``lattice.residual_px`` was measured on this run's white image (a fit, or a given lattice
        checked against it); False for a lattice given with no white image (its residual is its own, or 0)."""
        return self.white is not None

    def provenance(self) -> dict[str, Any]:
        """Plain data for metrics and the resolved config: the lattice and the rectified block."""
        return {"lattice": self.lattice.to_dict(), "lattice_source": self.source,
                "pitch_px": [float(p) for p in self.lattice.pitch_px], "angle_deg": float(self.lattice.angle_deg),
                "residual_px": float(self.lattice.residual_px), "rectified_shape": [int(v) for v in self.plan.output_shape],
                "first_lenslet": [int(v) for v in self.plan.first_lenslet]}


def _read_2d(path: str, key: str) -> np.ndarray:
    """The (y, x) image at ``path`` as float64; a ``ValueError`` naming the config ``key`` if it is not 2-D."""
    from lfdeconv.io import read_image

    arr, _ = read_image(path)
    if arr.ndim != 2:
        raise ValueError(f"{key}: {path} must be one image (y, x), got shape {arr.shape}")
    return np.asarray(arr, dtype=np.float64)


def prepare_raw(raw: "RawDataConfig", frame_shape: tuple[int, int]) -> RawPreparation:
    """Measure (or read) the lattice of ``data.raw`` and rectify its white and dark images.

    Parameters
    ----------
    raw : :class:`lfdeconv.config.RawDataConfig` with absolute paths.
    frame_shape : ``(Y, X)`` of the raw frames; the white and dark images must match it.
    """
    from lfdeconv.raw.rectification import DEFAULT_ORDER, plan_rectification, rectify

    order = DEFAULT_ORDER if raw.order is None else raw.order
    white = _read_2d(raw.white, "data.raw.white") if raw.white else None
    dark: float | np.ndarray | None = raw.dark if not isinstance(raw.dark, str) else _read_2d(raw.dark, "data.raw.dark")
    for key, img in (("data.raw.white", white), ("data.raw.dark", dark)):
        if isinstance(img, np.ndarray) and img.shape != tuple(frame_shape):
            raise ValueError(f"{key}: the image is {img.shape} but the raw frames are {tuple(frame_shape)}; "
                             "use the white and dark images of the same camera crop")
    lattice, source = raw_lattice(raw, white, dark)
    n = raw.pixels_per_lenslet
    plan = plan_rectification(frame_shape, lattice, n)
    white_r = rectify(white, lattice, n, order=order) if white is not None else None
    dark_r = rectify(dark, lattice, n, order=order) if isinstance(dark, np.ndarray) else dark
    return RawPreparation(lattice, source, plan, white_r, dark_r)


def given_lattice(raw: "RawDataConfig") -> "LensletLattice | None":
    """The lattice ``data.raw.lattice`` gives (a file, read and validated, or an inline mapping); None if none.

    Raises ``ValueError`` naming ``data.raw.lattice`` for a malformed one or one of another grid.
    """
    from lfdeconv.raw.lattice import LensletLattice, lattice_from_mapping

    if not raw.lattice:
        return None
    if isinstance(raw.lattice, Mapping):
        return lattice_from_mapping(raw.lattice, raw.grid, "data.raw.lattice")
    try:
        lattice = LensletLattice.from_yaml(raw.lattice)
    except ValueError as exc:
        raise ValueError(f"data.raw.lattice: {exc}") from None
    if lattice.grid != raw.grid:
        raise ValueError(f"data.raw.lattice: {raw.lattice} is a {lattice.grid} lattice but data.raw.grid is "
                         f"{raw.grid!r}")
    return lattice


def raw_lattice(raw: "RawDataConfig", white: np.ndarray | None, dark: float | np.ndarray | None
                ) -> tuple["LensletLattice", str]:
    """The run's lattice and where it came from (its residual is measured on ``white`` where there is one).

    A given lattice (``data.raw.lattice``) with a white image is measured against it
    (:func:`lfdeconv.raw.lattice_check.measure_against_white`) and refused where it does not fit;
    without one it is measured on the white image and refused where the fit is not usable
    (:func:`lfdeconv.raw.lattice_check.require_usable`, which warns of a marginal fit).
    """
    from lfdeconv.raw.lattice_check import given_misfit, measure_against_white, require_usable
    from lfdeconv.raw.lattice_fit import find_lattice

    given = given_lattice(raw)
    where = "an inline lattice (data.raw.lattice)" if isinstance(raw.lattice, Mapping) else f"read from {raw.lattice}"
    if given is not None and white is None:
        return given, where
    if given is None:
        try:
            lattice = find_lattice(white, grid=raw.grid, dark=dark)
        except ValueError as exc:
            raise ValueError(f"data.raw.white: {raw.white}: {exc}") from exc
        require_usable(lattice, f"data.raw.white: {raw.white}")
        return lattice, f"measured on {raw.white}"
    try:
        checked = measure_against_white(given, white, dark).lattice
    except ValueError as exc:
        raise ValueError(f"data.raw.white: {raw.white}: the lattice of data.raw.lattice cannot be checked on it: "
                         f"{exc}") from None
    misfit = given_misfit(checked)
    if misfit is not None:
        raise ValueError(
            f"data.raw.lattice: {where.removeprefix('read from ')} does not fit the white image {raw.white}: "
            f"{misfit} from the white image's {checked.n_lenslets} lenslets. Is it the "
            "lattice of this camera and crop? Recalibrate (`lfdeconv calibrate WHITE -o lattice.yaml`) or leave "
            "data.raw.lattice out to measure the lattice on data.raw.white")
    require_usable(checked, f"data.raw.lattice: {where.removeprefix('read from ')} against {raw.white}")
    return checked, f"{where}, measured against {raw.white}"


def calibrate_raw(raw: "RawDataConfig", frame_shape: tuple[int, int]) -> RawPreparation:
    """Deprecated name of :func:`prepare_raw` ("calibrate" now means only finding the lattice)."""
    warnings.warn("lfdeconv.raw.sensor.calibrate_raw is deprecated; use prepare_raw", DeprecationWarning, stacklevel=2)
    return prepare_raw(raw, frame_shape)


def __getattr__(name: str) -> Any:
    """``RawCalibration``: the deprecated name of :class:`RawPreparation` (warns)."""
    if name == "RawCalibration":
        warnings.warn("lfdeconv.raw.sensor.RawCalibration is deprecated; use RawPreparation", DeprecationWarning,
                      stacklevel=2)
        return RawPreparation
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def rectify_frame(raw: "RawDataConfig", preparation: RawPreparation, frame: np.ndarray) -> np.ndarray:
    """One raw frame ``(Y, X)`` resampled onto the rectified grid (nothing subtracted, nothing divided).

    Returns a ``preparation.plan.output_shape`` float array (ADU, as the frame).
    """
    from lfdeconv.raw.rectification import DEFAULT_ORDER, rectify

    order = DEFAULT_ORDER if raw.order is None else raw.order
    return rectify(np.asarray(frame), preparation.lattice, raw.pixels_per_lenslet, order=order)


def rectified_shape(raw: "RawDataConfig", frame_shape: tuple[int, int],
                    camera_optics: "str | os.PathLike | Mapping[str, Any] | OpticsParams | None" = None
                    ) -> tuple[int, int] | None:
    """The ``(Y, X)`` a raw frame rectifies to, before the lattice is measured (for memory and disk checks).

    Exact when ``raw.lattice`` names a lattice file; otherwise estimated from the camera optics'
    pixels per lenslet (``pitch_um / (pixel_um / relay_magnification)``), rounded up to whole
    lenslets (an upper bound: the rectification keeps only whole lenslets inside the frame).
    None when neither is known.
    """
    from lfdeconv.raw.rectification import plan_rectification
    from lfdeconv.simulate.params import lattice_period, optics_mapping

    n = raw.pixels_per_lenslet
    if raw.lattice:
        return plan_rectification(frame_shape, given_lattice(raw), n).output_shape
    if camera_optics is None:
        return None
    m = optics_mapping(camera_optics)
    try:
        camera_px = float(m["pitch_um"]) / (float(m["pixel_um"]) / float(m.get("relay_magnification", 1.0)))
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return None
    n_y, n_x = lattice_period(raw.grid, n)
    cells_y = -(-frame_shape[0] // (camera_px * n_y / n_x))  # hex cells are √3 pitches tall
    cells_x = -(-frame_shape[1] // camera_px)
    return (int(cells_y) * n_y, int(cells_x) * n_x)
