"""The ``lfdeconv`` command line: ``run``, ``demo``, ``calibrate``, ``transpose`` and ``info``.

User errors (bad configs, bad files, existing outputs, a full disk, an unwritable folder, too
little memory) print one line on stderr and exit with status 2, without a traceback; ``--debug``
shows the traceback. A reader that stops reading (``lfdeconv info ... | head``) ends the command
quietly with status 141, as with other command-line tools.
"""
from __future__ import annotations

import argparse
import errno
import logging
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from lfdeconv import __version__

__all__ = ["main", "build_parser"]

EXIT_USER_ERROR = 2
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what `cat` or `grep` return when the reader goes away


from lfdeconv.core.errors import UserError
from lfdeconv.core.resources import check_memory, check_whole_read
from lfdeconv.io.atomic import format_bytes
from lfdeconv.pipeline.report import Timer, progress, say  # noqa: F401
from lfdeconv.pipeline.runner import execute


def _user_errors() -> tuple[type[BaseException], ...]:
    import yaml

    from lfdeconv.io.errors import FormatError, OutputExistsError
    from lfdeconv.config.schema import ConfigError

    return (UserError, ConfigError, FormatError, OutputExistsError, OSError, MemoryError, ValueError, TypeError,
            FloatingPointError, yaml.YAMLError)


_OS_ADVICE = {errno.ENOSPC: "free some space or choose another output folder",
              errno.EDQUOT: "free some space or choose another output folder",
              errno.EROFS: "choose a folder you can write to", errno.EACCES: "choose a folder you can write to",
              errno.EPERM: "choose a folder you can write to"}


def _is_out_of_memory(exc: BaseException) -> bool:
    """MemoryError, or torch's allocation failures (CPU or GPU), which are RuntimeErrors."""
    if isinstance(exc, MemoryError):
        return True
    text = str(exc)
    return isinstance(exc, RuntimeError) and ("out of memory" in text.lower() or "can't allocate memory" in text
                                              or "not enough memory" in text)


def _error_message(exc: BaseException, command: str) -> str:
    """One line saying what went wrong and, where it helps, what to do."""
    import yaml

    if isinstance(exc, yaml.YAMLError):  # a YAML file read outside the config loader (optics, lattice)
        from lfdeconv.config.run_config import yaml_error_message

        mark = getattr(exc, "problem_mark", None)
        source = getattr(mark, "name", None) or "YAML"
        text = yaml_error_message(exc, source if source not in ("<unicode string>", "<file>") else "YAML")
    elif _is_out_of_memory(exc):
        advice = ("model fewer depths (scene.depths_um) or a region (scene.roi), crop the kernels "
                  "(scene.kernel_threshold) or use dtype float32" if command in ("run", "demo")
                  else "add --by-depth" if command == "transpose" else "use a machine with more memory")
        text = f"out of memory ({' '.join(str(exc).split()) or type(exc).__name__}); {advice}"
    elif isinstance(exc, OSError) and exc.strerror and len(exc.args) >= 2:  # raised by the OS, not by lfdeconv
        where = f"{exc.filename}: " if exc.filename else ""
        advice = _OS_ADVICE.get(exc.errno or -1)
        text = f"{where}{exc.strerror}" + (f"; {advice}" if advice else "")
    else:
        text = str(exc) or type(exc).__name__
    return "; ".join(part.strip() for part in text.splitlines() if part.strip())


def _silence_stdout() -> None:
    """Point stdout at the null device, so that flushing it again (at exit) cannot fail."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


# ---------------------------------------------------------------------------------------------
# transpose


def _transpose_depths(psf: Any, mode: str) -> tuple[Callable[[int], np.ndarray], float | None]:
    """A function giving depth z of the transposed PSF, reading only depth z of the input."""
    import lfdeconv

    dropped = [0.0, 0.0]  # dropped mass, total mass (compatibility mode only)

    def depth(z: int) -> np.ndarray:
        d = psf.depth(z)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", lfdeconv.CompatibilityWarning)
            out = lfdeconv.transpose_psf(d[None], mode=mode)[0]
        if mode == "prevedel":  # the warning carries the fraction this depth dropped
            total = float(d.sum(dtype=np.float64))
            fraction = next(w.message.dropped_fraction for w in caught if issubclass(w.category, lfdeconv.CompatibilityWarning))
            dropped[0] += fraction * total
            dropped[1] += total
        return out

    return depth, dropped


def _check_mat_output(dst: Path, psf: Any, mat_version: str) -> None:
    """Refuse a MAT-file output that cannot hold the result, before anything is computed."""
    from lfdeconv.io.psf_files import MAT_V5_LIMIT, matlab_class

    try:
        matlab_class(psf.dtype)
    except TypeError as exc:
        raise UserError(f"{dst}: {exc}") from None
    n_z, n_y, n_x, n_t, n_s = psf.shape
    nbytes = n_z * n_y * n_x * (n_t | 1) * (n_s | 1) * psf.dtype.itemsize
    if mat_version == "5" and nbytes >= MAT_V5_LIMIT:
        raise UserError(f"{dst}: the result takes {nbytes / 2**30:.1f} GiB, more than a v5 MAT-file holds (2 GiB "
                        "per variable); use --mat-version 7.3 (or auto)")


def _check_transpose_resources(psf: Any, dst: Path, by_depth: bool, with_input: bool) -> None:
    """Refuse a transpose whose result cannot fit on disk, or (in memory) whose PSF cannot fit in memory."""
    import torch

    from lfdeconv.io.atomic import check_free_space

    n_z, n_y, n_x, n_t, n_s = psf.shape
    out_bytes = n_z * n_y * n_x * (n_t | 1) * (n_s | 1) * psf.dtype.itemsize + (psf.nbytes if with_input else 0)
    check_free_space(dst.parent if str(dst.parent) else Path("."), out_bytes, dst.name)
    if not by_depth:
        check_memory(psf.nbytes + out_bytes, f"transposing {psf.path} in memory (the PSF and its transpose)",
                      torch.device("cpu"), "add --by-depth to transpose one depth at a time")


def cmd_transpose(args: argparse.Namespace) -> int:
    """``lfdeconv transpose PSF_IN -o HT_OUT``."""
    import lfdeconv
    from lfdeconv.io import PsfWriter, check_output, open_psf, psf_format
    from lfdeconv.io.atomic import OutputSet
    from lfdeconv.io.errors import require_file

    src, dst = Path(args.input), Path(args.output)
    require_file(src)
    check_output(dst, args.overwrite, inputs=[src])
    psf_format(dst)  # an unknown output type is refused before any work
    check_whole_read(src, "")
    t0 = time.perf_counter()
    # the output is staged beside its final name and appears only when complete (a killed run's
    # staging folder is removed by the next write into that folder)
    with OutputSet([dst], args.overwrite, inputs=[src]) as outputs, open_psf(src, mmap=True) as psf:
        out_kind = "Ht" if psf.kind == "H" else "H"
        how = ""
        if args.by_depth:
            how = ", read depth by depth" if psf.format == "mat73" else ", memory-mapped" if psf.memory_mapped else ""
        say(f"{src}: {psf.kind} {psf.shape} {psf.dtype} ({psf.format}{how}) -> {out_kind} in {dst}", args.quiet)
        if args.with_input and (args.by_depth or dst.suffix.lower() != ".mat"):
            raise UserError("--with-input writes a Prevedel-style .mat holding both arrays; it needs a .mat output "
                            "and works without --by-depth")
        if args.by_depth and not psf.memory_mapped:
            say(f"note: {psf.format} files cannot be memory-mapped; each depth is read as it is needed"
                 if psf.format != "mat5" else "note: MATLAB v5 files are read whole (use v7.3, npz or TIFF for "
                 "PSFs larger than memory)", args.quiet)
        period = psf.metadata.get("extra", {}).get("lenslet_period")
        if period is not None and tuple(period) != tuple(psf.shape[1:3]):
            raise UserError(f"{src} is a PSF on a coarser voxel grid ({psf.shape[1]} x {psf.shape[2]} voxels per "
                            f"{period[0]} x {period[1]}-pixel lenslet); `lfdeconv transpose` handles one voxel per "
                            "pixel only: use lfdeconv.transpose_psf(H, lenslet_period=...) in Python")
        if dst.suffix.lower() == ".mat":
            _check_mat_output(dst, psf, args.mat_version)
        _check_transpose_resources(psf, dst, args.by_depth, args.with_input)
        # keep the source's provenance (voxel size, optics, ...) so that H -> Ht -> H loses nothing
        meta = {**psf.metadata.get("extra", {}), "transpose_mode": args.mode, "source": str(src.resolve()),
                "source_kind": psf.kind}
        dropped = None
        if args.by_depth:
            depth, dropped = _transpose_depths(psf, args.mode)
            first = depth(0)
            shape = (psf.n_z, *first.shape)
            with PsfWriter(outputs.staged(dst), shape, first.dtype, out_kind, depths_um=psf.depths_um, metadata=meta,
                           overwrite=args.overwrite, inputs=[src], mat_version=args.mat_version) as writer:
                writer.write_depth(0, first)
                del first
                for z in progress(range(1, psf.n_z), args.quiet, "depths", initial=1, total=psf.n_z):
                    writer.write_depth(z, depth(z))
        else:
            H = psf.load()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", lfdeconv.CompatibilityWarning)
                Ht = lfdeconv.transpose_psf(H, mode=args.mode)
            if args.mode == "prevedel":
                dropped = [lfdeconv.prevedel_dropped_mass(H), 1.0]
            del caught
            if args.with_input:
                from lfdeconv.io import write_matlab

                write_matlab(outputs.staged(dst), **{psf.kind: H, out_kind: Ht}, depths_um=psf.depths_um, version=args.mat_version,
                             overwrite=args.overwrite)
                Ht = None
            del H
        if not args.by_depth and Ht is not None:
            with PsfWriter(outputs.staged(dst), Ht.shape, Ht.dtype, out_kind, depths_um=psf.depths_um, metadata=meta,
                           overwrite=args.overwrite, inputs=[src], mat_version=args.mat_version) as writer:
                for z in range(Ht.shape[0]):
                    writer.write_depth(z, Ht[z])
        outputs.publish()
    if dropped is not None and dropped[1] > 0:
        say(f"warning: mode 'prevedel' reproduces calcHt.m; it is not the exact adjoint and drops "
             f"{100 * dropped[0] / dropped[1]:.3g}% of the PSF's mass", args.quiet)
    say(f"wrote {dst} in {time.perf_counter() - t0:.2f} s", args.quiet)
    return 0


# ---------------------------------------------------------------------------------------------
# info


def _is_psf_tiff(path: Path) -> bool:
    from lfdeconv.io import tiff_info

    meta = tiff_info(path).metadata
    return meta.get("kind") in ("H", "Ht")


def _psf_report(path: Path) -> tuple[str, Any]:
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


def _image_report(path: Path) -> tuple[str, Any]:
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


def cmd_info(args: argparse.Namespace) -> int:
    """``lfdeconv info FILE [--plot [PNG]]``."""
    from lfdeconv.io import psf_format

    path = Path(args.file)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder; give a PSF, image or volume file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        is_psf = _is_psf_tiff(path)
    else:
        psf_format(path)  # raises for unknown types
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


# ---------------------------------------------------------------------------------------------
# run and demo

#: The built-in demo; ``configs/demo.yaml`` holds the same run (a test keeps them equal).
DEMO_CONFIG: dict[str, Any] = {
    "seed": 0,
    "dtype": "float32",
    "device": "cpu",
    "psf": {"simulate": {"optics": "small"}, "transpose": "exact", "save": "psf.npz"},
    "scene": {"depths_um": [-6.0, -3.0, 0.0, 3.0, 6.0], "background": 2.0},
    "reconstruction": {"method": "rl", "iterations": 40},
    "data": {"synthetic": {"phantom": "beads", "size": [63, 63], "count": 12, "photons": 300.0}},
    "output": {"dir": "runs/demo", "figure": "demo.png"},
}


def _cmd_run(args: argparse.Namespace) -> int:
    """``lfdeconv run CONFIG [--set KEY=VALUE ...]``."""
    from lfdeconv.config.run_config import load_config

    from lfdeconv.pipeline.series import EngineOptions

    cfg = load_config(args.config, args.overrides + _threads_override(args))
    engine = EngineOptions(workers=args.workers, processes=args.processes, scheduler=args.scheduler,
                           batch=args.batch, weights=args.weights)
    execute(cfg, overwrite=args.overwrite, quiet=args.quiet, resume=args.resume, engine=engine)
    return 0


def _threads_override(args: argparse.Namespace) -> list[str]:
    """``--threads N`` is ``--set threads=N`` (given last, so it wins)."""
    return [] if args.threads is None else [f"threads={args.threads}"]


def _add_threads_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", default=None, metavar="N|auto",
                   help="torch threads per process (default: the config's threads, auto: the cores shared among "
                        "the workers, fewer on a loaded machine; LFDECONV_THREADS=N sets the cores)")


def _cmd_demo(args: argparse.Namespace) -> int:
    """``lfdeconv demo``: the built-in demo run (no files needed)."""
    from lfdeconv.config.run_config import config_from_mapping

    overrides = list(args.overrides) + _threads_override(args)
    if args.out:
        overrides.append(f"output.dir={args.out}")
    cfg = config_from_mapping(DEMO_CONFIG, overrides, base_dir=Path.cwd())
    execute(cfg, overwrite=args.overwrite, quiet=args.quiet)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``lfdeconv calibrate WHITE [--dark DARK] [--grid square|hex] -o lattice.yaml``."""
    from lfdeconv.viz import figures
    from lfdeconv.io import check_output, read_image
    from lfdeconv.raw.lenslets import find_lattice

    out = Path(args.output)
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise UserError(f"-o {out}: the lattice is written as YAML; give a .yaml file name")
    figure = Path(args.figure) if args.figure else out.with_name(out.stem + ".png")
    if figure.suffix.lower() != ".png":
        raise UserError(f"--figure {figure}: the figure is written as PNG; give a .png file name")
    inputs = [p for p in (args.white, args.dark) if p]
    for p in (out, figure):
        check_output(p, args.overwrite, inputs)
    white, _ = read_image(args.white)
    if white.ndim != 2:
        raise UserError(f"{args.white}: a white image is one frame (y, x); the file holds shape {white.shape}")
    dark: Any = None
    if args.dark:
        try:
            dark = float(args.dark)
        except ValueError:
            dark, _ = read_image(args.dark)
            if dark.shape != white.shape:
                raise UserError(f"--dark {args.dark}: shape {dark.shape} differs from the white image's {white.shape}")
    t0 = time.perf_counter()
    try:
        lattice = find_lattice(white, grid=args.grid, dark=dark)
    except ValueError as exc:
        raise UserError(f"{args.white}: {exc}") from None
    seconds = time.perf_counter() - t0
    from lfdeconv.io.atomic import OutputSet

    # both files appear, or neither (one output set per folder: the figure's set is published first)
    from contextlib import ExitStack

    with ExitStack() as stack:
        folders = {out.resolve().parent: [out]}
        folders.setdefault(figure.resolve().parent, []).append(figure)
        sets = {}
        for paths in folders.values():
            one = stack.enter_context(OutputSet(paths, args.overwrite, inputs=inputs))
            sets.update({p: one for p in paths})
        lattice.to_yaml(sets[out].staged(out))
        figures.lattice_figure(sets[figure].staged(figure), white, lattice, pixel_um=args.pixel_um)
        for s in sorted(set(sets.values()), key=lambda s: s is sets[out]):
            s.publish()
    say(f"{lattice.grid} lattice of {lattice.n_lenslets} lenslets ({lattice.n_rejected} rejected): "
         f"{figures.pitch_text(lattice)}, angle {lattice.angle_deg:+.4f} deg, residual {lattice.residual_px:.4f} px RMS "
         f"({seconds:.2f} s)", args.quiet)
    say(f"wrote {out} and {figure}", args.quiet)
    return 0


# ---------------------------------------------------------------------------------------------
# parser and entry point


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``lfdeconv``."""
    top = argparse.ArgumentParser(add_help=False)
    top.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    top.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    # the same options after the command; SUPPRESS keeps a value given before the command
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks of errors")
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="print only errors")

    parser = argparse.ArgumentParser(
        prog="lfdeconv", parents=[top],
        description="Exact, fast 3D light-field deconvolution. Start with `lfdeconv demo`.")
    parser.add_argument("--version", action="version", version=f"lfdeconv {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("run", parents=[common], help="run a reconstruction described by a YAML config",
                       description="Run the reconstruction described by CONFIG; writes the volume, the resolved "
                                   "config (with the lfdeconv version) and the metrics to output.dir.")
    p.add_argument("config", help="run config (YAML), e.g. configs/demo.yaml")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set reconstruction.iterations=50 (repeatable)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    series = p.add_argument_group("time series (output.format: zarr)")
    series.add_argument("--resume", action="store_true",
                        help="finish the frames an interrupted run of the same config did not write")
    series.add_argument("--workers", type=int, default=1, metavar="N",
                        help="workers of the local Dask cluster (default 1; 0: in this process, without Dask)")
    series.add_argument("--processes", action="store_true",
                        help="local workers are processes (default: threads of this process)")
    series.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run the frames on an existing dask.distributed cluster, e.g. tcp://10.0.0.5:8786")
    series.add_argument("--batch", type=int, default=1, metavar="B", help="frames per task (default 1)")
    p.add_argument("--weights", choices=["both", "shared"], default="both",
                   help="projector memory: both polyphase weights (default), or the forward one used both ways "
                        "(about half the weights' memory, back projection 1.1-1.5x slower)")
    _add_threads_option(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("demo", parents=[common], help="simulate, reconstruct and plot a small example (no files needed)",
                       description="Simulate a small light-field PSF, image a phantom with Poisson noise, compute "
                                   "Ht, reconstruct with Richardson-Lucy, print PSNR/SSIM and timings, and write "
                                   "TIFFs and a PNG figure.")
    p.add_argument("--out", default=None, help="output folder (default: runs/demo)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a value of the built-in demo config (see configs/demo.yaml)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    _add_threads_option(p)
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("transpose", parents=[common], help="compute the transposed PSF Ht of a PSF file",
                       description="Read H from PSF_IN (.npz, .tif, .mat v5/v7.3) and write Ht to -o (format from "
                                   "its extension). Applied to Ht it gives H back.")
    p.add_argument("input", metavar="PSF_IN")
    p.add_argument("-o", "--output", required=True, metavar="HT_OUT")
    p.add_argument("--mode", choices=["exact", "prevedel"], default="exact",
                   help="exact (default): the true adjoint; prevedel: reproduce calcHt.m")
    p.add_argument("--by-depth", action="store_true",
                   help="stream depth by depth from a memory-mapped input (for PSFs larger than memory)")
    p.add_argument("--mat-version", choices=["auto", "5", "7.3"], default="auto",
                   help="MAT-file version of a .mat output (auto: v5 below 2 GiB, else v7.3)")
    p.add_argument("--with-input", action="store_true",
                   help="for a .mat output: store the input too (H and Ht in one file, as Prevedel's code does)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.set_defaults(func=cmd_transpose)

    p = sub.add_parser("calibrate", parents=[common], help="measure the lenslet lattice on a white image",
                       description="Measure the lenslet lattice (pitch, angle, offset) on a white (radiometry) image "
                                   "and write it as YAML for data.raw.lattice, with a figure of the fitted centres.")
    p.add_argument("white", metavar="WHITE", help="white image (TIFF, one frame)")
    p.add_argument("--dark", default=None, metavar="DARK", help="dark frame (TIFF) or a number, subtracted first")
    p.add_argument("--grid", choices=["square", "hex"], default="square", help="lenslet grid (default: square)")
    p.add_argument("-o", "--output", required=True, metavar="LATTICE_YAML")
    p.add_argument("--figure", default=None, metavar="PNG",
                   help="the figure of the fitted centres (default: beside -o, with .png)")
    p.add_argument("--pixel-um", type=float, default=None, help="camera pixel size in µm, for the figure's axes")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("info", parents=[common], help="describe a PSF, image or volume file",
                       description="Print shape, dtype, layout, depths, support per depth and memory of a PSF file, "
                                   "or the shape, calibration and values of an image or volume.")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--plot", nargs="?", const="auto", default=None, metavar="PNG",
                   help="also write a picture (default: FILE's stem + _info.png, beside FILE)")
    p.add_argument("-o", "--output", default=None, metavar="PNG", help="write the picture to PNG (implies --plot)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing picture")
    p.set_defaults(func=cmd_info)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``lfdeconv`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return EXIT_USER_ERROR
    if not args.debug:
        logging.getLogger("tifffile").setLevel(logging.CRITICAL)
    try:
        status = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe (`lfdeconv info ... | head`) shows here, not at exit
        return status
    except KeyboardInterrupt:
        print("lfdeconv: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader stopped reading: stop quietly, as other command-line tools do
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except Exception as exc:
        if args.debug:
            raise
        if isinstance(exc, _user_errors()) or _is_out_of_memory(exc):
            print(f"lfdeconv {args.command}: error: {_error_message(exc, args.command)}", file=sys.stderr)
            return EXIT_USER_ERROR
        # a bug: say so, briefly
        print(f"lfdeconv {args.command}: internal error: {type(exc).__name__}: {_error_message(exc, args.command)} "
              "(run again with --debug for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
