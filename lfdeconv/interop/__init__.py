"""Adapters that let other operator libraries use a :class:`lfdeconv.LightFieldProjector`.

Each adapter lives in its own module and imports its library only when that module is imported:
``from lfdeconv.interop.deepinv import LightFieldPhysics`` needs ``pip install lfdeconv[deepinv]``.
"""
