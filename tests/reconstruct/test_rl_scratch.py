"""RL with the projections' reused GEMM scratch gives the bits of fresh scratch; the buffer is kept between calls."""
from __future__ import annotations

import torch

import lfdeconv
from lfdeconv.projector import correlate
from lfdeconv.reconstruct import RichardsonLucy


def test_reused_scratch_gives_the_bits_of_fresh_scratch(gen, monkeypatch):
    H = torch.rand(3, 3, 3, 17, 17, generator=gen)
    P = lfdeconv.LightFieldProjector(H, lenslet_period=(5, 5), background=0.2)
    image = P(torch.rand(P.volume_shape((30, 35)), generator=gen)) + 0.1
    reused = RichardsonLucy(P, max_iter=6, accelerate=True)(image)
    again = RichardsonLucy(P, max_iter=6, accelerate=True)(image)
    monkeypatch.setattr(correlate, "scratch_buffer", lambda like, n: torch.full((n,), float("nan"), dtype=like.dtype))
    fresh = RichardsonLucy(P, max_iter=6, accelerate=True)(image)  # scratch never reused (and poisoned with NaN)
    assert torch.equal(reused, again) and torch.equal(reused, fresh)


def test_scratch_is_kept_per_dtype_and_bounded():
    a = correlate.scratch_buffer(torch.empty(0), 100)
    b = correlate.scratch_buffer(torch.empty(0), 50)
    assert b.data_ptr() == a.data_ptr() and b.numel() == 50  # the same memory, reused
    c = correlate.scratch_buffer(torch.empty(0, dtype=torch.float64), 50)
    assert c.dtype == torch.float64 and c.data_ptr() != a.data_ptr()
    big = 2 * correlate.IM2COL_SCRATCH_ELEMENTS + 1
    d = correlate.scratch_buffer(torch.empty(0, dtype=torch.float16), big)
    e = correlate.scratch_buffer(torch.empty(0, dtype=torch.float16), 10)
    assert d.numel() == big and e.data_ptr() != d.data_ptr()  # one above twice the bound is not kept
