"""Learned reconstruction on the exact operator: training data, unrolled and direct networks, training, model files.

Modules: :mod:`~lfdeconv.reconstruct.learned.dataset` (random scenes imaged by the projector),
:mod:`~lfdeconv.reconstruct.learned.models` (:class:`UnrolledRL`, :class:`DirectUNet`),
:mod:`~lfdeconv.reconstruct.learned.training` (the training loop, checkpoints, bit-identical resume),
:mod:`~lfdeconv.reconstruct.learned.model_file` (``model.pt``: weights, config, the geometry's hash) and
:mod:`~lfdeconv.reconstruct.learned.selfsupervised` (fine-tuning on a measured frame).
"""
