"""The ``lfdeconv`` command line: ``run``, ``demo``, ``transpose``, ``calibrate``, ``info``.

One module per command (:mod:`lfdeconv.cli.run`, ...), each registering its own sub-parser;
:mod:`lfdeconv.cli.app` assembles them (:func:`build_parser`) and runs one (:func:`main`).
"""
from lfdeconv.cli.app import build_parser, main

__all__ = ["build_parser", "main"]
