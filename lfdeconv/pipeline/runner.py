"""The old home of :func:`execute`; it now lives in :mod:`lfdeconv.pipeline.run` (kept for the command line)."""
from lfdeconv.pipeline.run import execute

__all__ = ["execute"]
