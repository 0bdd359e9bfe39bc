"""The lfdeconv napari plugin (npe2; ``pip install "lfdeconv[napari]"``), named ``lfdeconv`` in napari's menus.

Its manifest is ``napari.yaml`` beside this file, registered under the ``napari.manifest`` entry point.

==============================================  =======================================================
:mod:`lfdeconv.interop.napari.reader`            opens series stores (``.zarr``) and volume / image TIFFs
:mod:`lfdeconv.interop.napari.calibrate`         the *Calibrate lenslets* widget (:func:`lfdeconv.raw.find_lattice`)
:mod:`lfdeconv.interop.napari.runs`              run configs from widget values, progress and cancelling
:mod:`lfdeconv.interop.napari.reconstruct`       the *Reconstruct* and *Series* widgets
:mod:`lfdeconv.interop.napari.sample`            the vesicle of ``examples/guv`` as sample data
==============================================  =======================================================

Importing this package imports neither napari nor Qt; the widget modules do.
"""
