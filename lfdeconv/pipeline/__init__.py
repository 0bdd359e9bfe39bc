"""A run, stage by stage, over one typed :class:`~lfdeconv.pipeline.context.RunContext`.

- :mod:`~lfdeconv.pipeline.run`: :func:`~lfdeconv.pipeline.run.execute`, the orchestration;
- :mod:`~lfdeconv.pipeline.context`: the run context, the frames (``FrameRef``), the output plan, the stages;
- :mod:`~lfdeconv.pipeline.inputs`: the frames, the input files and options, the output files;
- :mod:`~lfdeconv.pipeline.memory`: the memory and disk a run needs, checked before the PSF is read;
- :mod:`~lfdeconv.pipeline.psf_source`: the PSF read or simulated (``LoadedPSF``);
- :mod:`~lfdeconv.pipeline.model`: the projector, the background, the raw model;
- :mod:`~lfdeconv.pipeline.prepare`: a frame read, rectified, cropped, divided, checked;
- :mod:`~lfdeconv.pipeline.synthetic`: the synthetic data of a demo (a phantom imaged with Poisson noise);
- :mod:`~lfdeconv.pipeline.solve`: Richardson–Lucy and the gradient method on one image or a batch;
- :mod:`~lfdeconv.pipeline.outputs`: the metrics record, the figure, the files and the provenance;
- :mod:`~lfdeconv.pipeline.series`: the same stages over many frames into an OME-Zarr store;
- :mod:`~lfdeconv.pipeline.engine`: where the frames of a series run (Dask or this process);
- :mod:`~lfdeconv.pipeline.report`: the log, progress bars and step timings.
"""
from lfdeconv.pipeline.run import execute

__all__ = ["execute"]
