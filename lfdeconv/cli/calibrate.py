"""``lfdeconv calibrate WHITE [--dark DARK] [--grid square|hex] -o lattice.yaml``: find the lenslet lattice.

In lfdeconv "calibrate" means only this: measuring the lenslet lattice (pitch, angle, offset) on a
white image (:func:`lfdeconv.raw.find_lattice`), for ``data.raw.lattice``. Fitting optical
parameters to a measured PSF is :func:`lfdeconv.fit_psf` (:mod:`lfdeconv.simulate.fit`); preparing a raw frame for a run
is ``lfdeconv.raw.sensor.prepare_raw``.
"""
from __future__ import annotations

import argparse
import time
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING

from lfdeconv.cli.options import SubParsers, add_overwrite_option
from lfdeconv.core.errors import UserError

if TYPE_CHECKING:  # numpy and the pipeline are imported when the command runs, not for --help
    import numpy as np

__all__ = ["cmd_calibrate", "register"]


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Find the lattice on the white image (dark subtracted) and write its YAML and figure, both or neither."""
    from lfdeconv.io import check_output, read_image
    from lfdeconv.io.atomic import OutputSet
    from lfdeconv.pipeline.report import say
    from lfdeconv.raw import find_lattice
    from lfdeconv.raw.lattice import pitch_text
    from lfdeconv.viz import figures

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
    dark: float | np.ndarray | None = None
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
    # both files appear, or neither (one output set per folder: the figure's set is published first)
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
         f"{pitch_text(lattice)}, angle {lattice.angle_deg:+.4f} deg, residual {lattice.residual_px:.4f} px RMS "
         f"({seconds:.2f} s)", args.quiet)
    say(f"wrote {out} and {figure}", args.quiet)
    return 0


def register(sub: SubParsers, parents: list[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``calibrate`` command to ``sub``."""
    p = sub.add_parser("calibrate", parents=parents, help="find the lenslet lattice on a white image",
                       description="Find the lenslet lattice (pitch, angle, offset) on a white (radiometry) image "
                                   "and write it as YAML for data.raw.lattice, with a figure of the fitted centres. "
                                   "This is all `calibrate` does: it fits no optics and changes no frame.")
    p.add_argument("white", metavar="WHITE", help="white image (TIFF, one frame)")
    p.add_argument("--dark", default=None, metavar="DARK", help="dark frame (TIFF) or a number, subtracted first")
    p.add_argument("--grid", choices=["square", "hex"], default="square", help="lenslet grid (default: square)")
    p.add_argument("-o", "--output", required=True, metavar="LATTICE_YAML")
    p.add_argument("--figure", default=None, metavar="PNG",
                   help="the figure of the fitted centres (default: beside -o, with .png)")
    p.add_argument("--pixel-um", type=float, default=None, help="camera pixel size in µm, for the figure's axes")
    add_overwrite_option(p)
    p.set_defaults(func=cmd_calibrate)
    return p
