"""The ``lfdeconv`` command line: ``run``, ``demo``, ``transpose``, ``info``, ``calibrate``."""
from lfdeconv.cli.app import build_parser, main

__all__ = ["build_parser", "main"]
