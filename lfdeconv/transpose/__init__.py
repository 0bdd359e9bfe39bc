"""The exact transposed PSF ``Ht``: the index mapping between ``H`` and ``Ht`` and the compiled gather that applies it."""
