"""``lfdeconv info FILE [--plot [PNG]]``: describe a PSF, image or volume file, or a series store.

For a PSF (or Ht; .npz, .npy, .tif, .mat): format, layout, shape, memory, the depths and each
depth's kernel support; for an image or a volume (TIFF): shape, pixel spacing, depths and values;
for an OME-Zarr series store (``.zarr``): the frames done, the shape and the voxel size.
``--plot`` draws a picture (not of a store).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from lfdeconv.cli.options import SubParsers, add_overwrite_option

__all__ = ["cmd_info", "register"]


def _is_psf_tiff(path: Path) -> bool:
    """Whether a TIFF holds a PSF (H or Ht, written by lfdeconv) rather than an image or a volume."""
    from lfdeconv.io import tiff_info

    meta = tiff_info(path).metadata
    return meta.get("kind") in ("H", "Ht")


def _psf_report(path: Path) -> tuple[str, dict[str, Any]]:
    """The text ``lfdeconv info`` prints for a PSF file, and what its picture needs."""
    import numpy as np

    from lfdeconv.core.resources import format_bytes
    from lfdeconv.io import kernel_bounding_box, open_psf

    lines = []
    with open_psf(path, mmap=True) as psf:
        n_z, n_y, n_x, n_t, n_s = psf.shape
        axes = ("z", "pixel_class_y", "pixel_class_x", "kernel_y", "kernel_x") if psf.kind == "Ht" else \
            ("z", "class_y", "class_x", "kernel_y", "kernel_x")
        how = ", read depth by depth" if psf.format == "mat73" else ", memory-mapped" if psf.memory_mapped else ""
        lines.append(f"file:    {path} ({psf.format}{how})")
        lines.append(f"holds:   {psf.kind} ({'transposed PSF' if psf.kind == 'Ht' else 'PSF'})")
        lines.append(f"shape:   {psf.shape}  dtype {psf.dtype}")
        lines.append(f"layout:  ({', '.join(axes)})")
        lines.append(f"period:  {n_y} x {n_x} pixels (classes); kernel {n_t} x {n_s} pixels")
        lines.append(f"memory:  {format_bytes(psf.nbytes)}"
                     + (f" (Ht with odd kernel: {format_bytes(psf.nbytes / (n_t * n_s) * (n_t | 1) * (n_s | 1))})"
                        if psf.kind == "H" and (n_t % 2 == 0 or n_s % 2 == 0) else ""))
        if psf.metadata.get("extra", {}).get("transpose_mode"):
            lines.append(f"made by: transpose mode {psf.metadata['extra']['transpose_mode']!r}")
        if psf.ca_index is not None:
            lines.append("CAindex: " + ", ".join(f"[{a + 1}, {b}]" for a, b in psf.ca_index) + " (1-based, honoured)")
        lines.append("depths and support (nonzero kernel taps, rows x cols):")
        sums = []
        for z in range(n_z):
            d = psf.depth(z)
            sup = kernel_bounding_box(d)
            sums.append(d.sum(axis=(0, 1), dtype=np.float64))
            label = f"{psf.depths_um[z]:+9.3f} um" if psf.depths_um else f"z[{z}]".rjust(12)
            if sup is None:
                lines.append(f"  {label}: all zero")
            else:
                (r0, r1), (c0, c1) = sup
                lines.append(f"  {label}: rows {r0}..{r1}, cols {c0}..{c1} ({r1 - r0 + 1} x {c1 - c0 + 1} of "
                             f"{n_t} x {n_s}); sum {float(sums[-1].sum()):.4g}")
        data = {"kind": psf.kind, "depths_um": psf.depths_um, "class_sums": np.stack(sums), "shape": psf.shape}
    return "\n".join(lines), data


def _image_report(path: Path) -> tuple[str, dict[str, Any]]:
    """The text ``lfdeconv info`` prints for an image or a volume (TIFF), and the array."""
    import numpy as np

    from lfdeconv.core.resources import format_bytes
    from lfdeconv.io import open_tiff, tiff_info

    info = tiff_info(path)
    with open_tiff(path) as tif:
        data = tif.series[0].asarray()
    kind = {"ZYX": "volume", "TYX": "time series of images", "YX": "image"}.get(info.axes, "stack")
    if "S" in info.axes:
        kind = "RGB / multi-sample image (not usable as light-field data: save a single channel)"
    elif info.axes not in ("ZYX", "TYX", "YX") and data.ndim == 3:
        kind = "3-D stack (read as frames TYX when used as data)"
    lines = [f"file:    {path} (TIFF{', ImageJ' if info.imagej else ''})",
             f"holds:   {kind}",
             f"shape:   {tuple(data.shape)}  dtype {data.dtype}  axes {info.axes}",
             f"memory:  {format_bytes(data.nbytes)}"]
    if info.spacing_um:
        lines.append(f"spacing: {' x '.join(f'{s:g}' for s in info.spacing_um)} {info.unit or ''} "
                     f"({'dz, dy, dx' if len(info.spacing_um) == 3 else 'dy, dx'})")
    if info.depths_um:
        lines.append("depths:  " + ", ".join(f"{d:g}" for d in info.depths_um) + " um")
    if data.size:
        lines.append(f"values:  min {float(data.min()):.4g}, max {float(data.max()):.4g}, "
                     f"mean {float(data.mean(dtype=np.float64)):.4g}")
    return "\n".join(lines), {"array": data, "info": info}


def _store_report(path: Path) -> str:
    """The text ``lfdeconv info`` prints for an OME-Zarr series store: frames done, shape, voxel size."""
    import zarr

    from lfdeconv.io.zarr_store import MANIFEST, read_journal

    try:
        group = zarr.open_group(str(path), mode="r")
    except Exception as exc:  # noqa: BLE001 - any unreadable store is one line
        raise ValueError(f"{path}: not a readable Zarr store ({type(exc).__name__}: {exc})") from None
    attrs = dict(group.attrs)
    scales = attrs.get("multiscales") or [{}]
    dataset = (scales[0].get("datasets") or [{}])[0]
    name = dataset.get("path", "0")
    if name not in group:
        raise ValueError(f"{path}: a Zarr store without the array {name!r} its metadata names; it is no lfdeconv "
                         "series store")
    array = group[name]
    axes = "".join(a.get("name", "?") for a in scales[0].get("axes", [])) or "?"
    scale = next((t.get("scale") for t in dataset.get("coordinateTransformations", []) if t.get("type") == "scale"),
                 None)
    lines = [f"file:    {path} (OME-Zarr series store)", f"shape:   {tuple(array.shape)}  dtype {array.dtype}  axes {axes}"]
    if scale and len(scale) == 4:
        lines.append(f"voxel:   {' x '.join(f'{float(v):g}' for v in scale[1:])} um (dz, dy, dx)")
    manifest = path / MANIFEST
    if manifest.is_file():
        journal = read_journal(manifest)
        n_frames = int(array.shape[0])
        done = sorted(t for t, r in journal.records.items() if r.get("status") == "done" and 0 <= t < n_frames)
        failed = sorted(t for t, r in journal.records.items() if r.get("status") == "failed")
        lines.append(f"frames:  {len(done)} of {n_frames} done" + (f", {len(failed)} failed" if failed else "")
                     + (", the rest not yet written (NaN)" if len(done) + len(failed) < n_frames else ""))
        header = journal.header
        lines.append(f"written: by lfdeconv {header.get('lfdeconv_version', '?')}, config hash "
                     f"{str(header.get('config_hash', '?'))[:12]}")
        for t in failed[:5]:
            lines.append(f"  frame {t} failed: {journal.records[t].get('reason', '')}")
    else:
        lines.append(f"frames:  unknown (no {MANIFEST}: not written by lfdeconv)")
    z_info = attrs.get("lfdeconv", {})
    if z_info.get("z_order"):
        lines.append(f"z order: {z_info['z_order']}" + (f" ({z_info['z_order_means']})" if z_info.get("z_order_means")
                                                         else ""))
    return "\n".join(lines)


def cmd_info(args: argparse.Namespace) -> int:
    """Print the report of a PSF, image or volume file (or a series store); with ``--plot`` or ``-o``, draw its picture."""
    from lfdeconv.io.psf_meta import psf_read_format

    path = Path(args.file)
    if path.is_dir() and (path.suffix.lower() == ".zarr" or (path / ".zgroup").is_file()
                          or (path / "zarr.json").is_file()):
        if args.plot is not None or args.output is not None:
            raise ValueError(f"info: {path} is a series store; --plot draws PSF, image and volume files only")
        print(_store_report(path))
        return 0
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder; give a PSF, image or volume file, or a .zarr series store")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        is_psf = _is_psf_tiff(path)
    else:
        psf_read_format(path)  # raises for unknown types
        is_psf = True
    plot = None
    if args.plot is not None or args.output is not None:
        from lfdeconv.io import check_output

        if args.output is not None and args.plot not in (None, "auto"):
            raise ValueError("info: name the picture once, with --plot PNG or with -o PNG")
        named = args.output if args.output is not None else args.plot
        plot = Path(named) if named != "auto" else path.with_name(f"{path.stem}_info.png")
        check_output(plot, args.overwrite, inputs=[path])
    text, data = _psf_report(path) if is_psf else _image_report(path)
    print(text)
    if plot is not None:
        from lfdeconv.viz import figures

        if is_psf:
            figures.psf_info_figure(data["class_sums"], plot, kind=data["kind"], depths_um=data["depths_um"],
                                    title=path.name, overwrite=args.overwrite)
        else:
            figures.image_info_figure(data["array"], plot, info=data["info"], title=path.name,
                                      overwrite=args.overwrite)
        print(f"wrote {plot}")
    return 0


def register(sub: SubParsers, parents: list[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``info`` command to ``sub``."""
    p = sub.add_parser("info", parents=parents, help="describe a PSF, image or volume file, or a series store",
                       description="Print shape, dtype, layout, depths, support per depth and memory of a PSF file "
                                   "(.npz, .npy, .tif, .mat), the shape, pixel spacing and values of an image or "
                                   "volume, or the frames done, shape and voxel size of an OME-Zarr series store.")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--plot", nargs="?", const="auto", default=None, metavar="PNG",
                   help="also write a picture (default: FILE's stem + _info.png, beside FILE)")
    p.add_argument("-o", "--output", default=None, metavar="PNG", help="write the picture to PNG (implies --plot)")
    add_overwrite_option(p, "replace an existing picture")
    p.set_defaults(func=cmd_info)
    return p
