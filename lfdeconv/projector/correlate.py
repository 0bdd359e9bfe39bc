"""The GEMM kernels: multichannel 2-D cross-correlation with a tap-major weight, and its adjoint.

:func:`polyphase_correlate` runs as per-tap GEMMs (``"tap"``), row runs of taps concatenated
along the inner dimension (``"im2col"``, the back weight) or a tall GEMM of stacked tap matrices
(``"col2im"``, the forward weight); :func:`choose_strategy` picks one. Scratch is allocated only by
:func:`scratch_buffer` and stays within :data:`IM2COL_SCRATCH_ELEMENTS` (at least one tap's block).
:func:`space_to_depth` / :func:`depth_to_space` move lenslet classes into channels and back.
"""
from __future__ import annotations

import functools
import threading
from typing import Sequence

import numpy as np
import torch

from lfdeconv.projector.plan import TapPrefix


#: GEMM strategy rule, from ``scripts/bench_projector.py --table`` and ``--psf`` (one thread): the
#: im2col GEMM (a row's taps concatenated along the inner dimension) wins where one tap's GEMM is
#: below about 1.2e8 multiply–accumulates, or where its inner dimension ``C_in`` is short (below
#: 100: each per-tap GEMM then reads and writes its whole output for few multiply–accumulates; the
#: vesicle's 47-depth back projection at 8 pixels per lenslet). Elsewhere (periods 10–19, 40–60
#: lenslets) both are within the noise of a shared machine or per-tap is ahead (0.83 against 0.75
#: at period 11, 40 lenslets), and per-tap copies nothing.
IM2COL_MAX_TAP_MACS = 1.2e8
IM2COL_MAX_INNER = 100
#: Elements of im2col scratch (16 MB in float32): the copied columns of a run of taps.
IM2COL_SCRATCH_ELEMENTS = 1 << 22

#: The forward's rule: its per-tap GEMMs have only the ``N²`` pixel classes as rows; col2im
#: (:func:`correlate_col2im`) stacks a run of taps' matrices into one tall GEMM over the input's
#: columns. It measured faster than the per-tap GEMMs at every period and size tried (5–19 pixels
#: per lenslet, 10–60 lenslets, the 47-depth vesicle PSF: 0.77–0.90 of their time at the larger
#: sizes), so it is taken wherever one tap's block fits the scratch.

STRATEGIES = ("auto", "tap", "im2col", "col2im")


_SCRATCH = threading.local()  # per thread: (dtype, device) -> the reused scratch tensor


def scratch_buffer(like: torch.Tensor, elements: int) -> torch.Tensor:
    """An uninitialised 1-D buffer of ``elements`` entries of ``like``'s dtype and device: the GEMM scratch.

    The one place the im2col and col2im kernels take scratch (a seam for tests that check the
    bound :data:`IM2COL_SCRATCH_ELEMENTS`). The buffer is kept per thread, dtype and device and
    reused by the next projection (no allocation, no fresh pages to fault in, warm in cache: inside
    an iterative method the projections otherwise paid both); one of up to twice the bound is kept,
    a larger one is allocated per call. Callers overwrite what they read and keep no view of it.
    """
    cache = getattr(_SCRATCH, "buffers", None)
    if cache is None:
        cache = _SCRATCH.buffers = {}
    key = (like.dtype, like.device)
    buf = cache.get(key)
    if buf is not None and buf.numel() >= elements:
        return buf[:elements]
    buf = like.new_empty(elements)
    if elements <= 2 * IM2COL_SCRATCH_ELEMENTS:
        cache[key] = buf
    return buf


def choose_strategy(weight: torch.Tensor, columns: int, track: bool) -> str:
    """The GEMM form for ``weight`` and ``columns`` output (or input) blocks of all frames.

    A weight whose tap matrices are stored transposed (the back weight) takes ``"im2col"`` where
    it wins; a row-major one (the forward weight) takes ``"col2im"`` where it wins; else, and
    under autograd, ``"tap"``.
    """
    T_y, T_x, C_out, C_in = weight.shape
    if track:
        return "tap"
    if weight.is_contiguous():
        return "tap" if C_out * columns > IM2COL_SCRATCH_ELEMENTS else "col2im"  # one tap's block must fit the scratch
    if not weight.transpose(2, 3).is_contiguous() or columns * C_in > IM2COL_SCRATCH_ELEMENTS:
        return "tap"
    return "im2col" if C_in < IM2COL_MAX_INNER or C_out * C_in * columns < IM2COL_MAX_TAP_MACS else "tap"


def tap_runs(rows: Sequence[int], max_len: int) -> list[tuple[int, int, int]]:
    """Consecutive taps ``(t0, t1, r)`` of one tap row to fuse into one GEMM with ``r`` output rows.

    Inactive taps (``rows == 0``) are skipped; a run's ``r`` is the largest of its taps (a
    superset, exact), and a run grows only while that multiplies at most 1/8 more zeros.
    """
    return list(_tap_runs_cached(tuple(int(r) for r in rows), int(max_len)))


@functools.lru_cache(maxsize=4096)
def _im2col_row_runs(prefix: TapPrefix, max_len: int) -> tuple[tuple[int, int, int, int], ...]:
    """``(t_y, t0, t1, r)`` of every tap row's runs (:func:`tap_runs` of the rows' output prefixes), computed once per prefix."""
    T_y, T_x = prefix.shape
    return tuple((t_y, t0, t1, r) for t_y in range(T_y)
                 for t0, t1, r in _tap_runs_cached(tuple(prefix.at(t_y, t)[0] for t in range(T_x)), max_len))


@functools.lru_cache(maxsize=4096)
def _tap_runs_cached(rows: tuple[int, ...], max_len: int) -> tuple[tuple[int, int, int], ...]:
    """:func:`tap_runs`, computed once per ``(rows, max_len)``: a projection's runs repeat every call."""
    runs, t, n = [], 0, len(rows)
    while t < n:
        if rows[t] == 0:
            t += 1
            continue
        t1, r, total = t + 1, rows[t], rows[t]
        while t1 < n and t1 - t < max_len and rows[t1] > 0 and max(r, rows[t1]) * (t1 - t + 1) <= 1.125 * (total + rows[t1]):
            r, total, t1 = max(r, rows[t1]), total + rows[t1], t1 + 1
        runs.append((t, t1, r))
        t = t1
    return tuple(runs)


def _correlate_im2col(x: torch.Tensor, weight: torch.Tensor, prefix: TapPrefix) -> torch.Tensor:
    """:func:`polyphase_correlate` as one GEMM per run of taps of a tap row (im2col, output channel-last).

    ``out^T (B·A, C_out) += col (B·A, c·C_in) @ W (c·C_in, C_out)``: ``col`` holds the ``c`` taps'
    shifted input windows side by side (a copy of ``1/C_out`` of the GEMM's work) and ``W`` is a
    view of the weight, whose tap matrices are stored transposed. Where every tap's window fits
    the scratch and the taps' output prefixes differ little, all taps are one GEMM
    (``K = T_y·T_x·C_in``): small images at small periods, whose per-row GEMMs are too small to
    keep two cores busy. Scratch ≤ :data:`IM2COL_SCRATCH_ELEMENTS` (at least one tap's window).
    """
    B, C_in, Hp, Wp = x.shape
    T_y, T_x, C_out, _ = weight.shape
    A_y, A_x = Hp - T_y + 1, Wp - T_x + 1
    M = B * A_y * A_x
    wT = weight.transpose(2, 3)  # (T_y, T_x, C_in, C_out), contiguous
    xc = x.permute(0, 2, 3, 1).contiguous()  # channel-last (B, Hp, Wp, C_in)
    out = x.new_zeros((B, A_y, A_x, C_out))
    o2 = out.view(M, C_out)
    rows_all = prefix.rows
    r_max = max(rows_all)
    if r_max == 0:
        return out.permute(0, 3, 1, 2)
    if M * C_in * T_y * T_x <= IM2COL_SCRATCH_ELEMENTS and 8 * sum(rows_all) >= 7 * r_max * len(rows_all):
        # small problems: every tap in one GEMM (K = T·C_in), when that multiplies ≤ 1/8 more zeros
        src = xc.as_strided((B, A_y, A_x, T_y, T_x, C_in), (Hp * Wp * C_in, Wp * C_in, C_in, Wp * C_in, C_in, 1),
                            xc.storage_offset())
        col = scratch_buffer(x, M * T_y * T_x * C_in).view(B, A_y, A_x, T_y, T_x, C_in)
        col.copy_(src)
        o2[:, :r_max].addmm_(col.view(M, T_y * T_x * C_in), wT.reshape(T_y * T_x * C_in, C_out)[:, :r_max])
        return out.permute(0, 3, 1, 2)
    max_len = max(1, min(T_x, IM2COL_SCRATCH_ELEMENTS // max(1, M * C_in)))
    scratch = scratch_buffer(x, M * C_in * max_len)
    strides = (Hp * Wp * C_in, Wp * C_in, C_in, C_in, 1)
    for t_y, t0, t1, r in _im2col_row_runs(prefix, max_len):  # per tap row, its runs (cached per prefix)
        c = t1 - t0
        src = xc.as_strided((B, A_y, A_x, c, C_in), strides, xc.storage_offset() + (t_y * Wp + t0) * C_in)
        col = scratch[: M * c * C_in].view(B, A_y, A_x, c, C_in)
        col.copy_(src)
        o2[:, :r].addmm_(col.view(M, c * C_in), wT[t_y, t0:t1].reshape(c * C_in, C_out)[:, :r])
    return out.permute(0, 3, 1, 2)


def tap_sum_applies(out: torch.Tensor) -> bool:
    """The compiled shifted sum serves CPU float32/float64 tensors outside autograd."""
    from lfdeconv.projector.tapsum import tap_sum_supports

    return out.device.type == "cpu" and not out.requires_grad and tap_sum_supports(np.empty(0, dtype=out.numpy().dtype))


def correlate_col2im(x: torch.Tensor, weight: torch.Tensor, prefix: TapPrefix, offset: tuple[int, int] = (0, 0),
                      out_blocks: tuple[int, int] | None = None) -> torch.Tensor:
    """``out[b, :, p] = Σ_t W_t · x[b, :, p + t − offset]`` as one tall GEMM per run of taps (col2im).

    ``x`` ``(B, C_in, A_y, A_x)``, a row-major tap-major ``weight`` ``(T_y, T_x, C_out, C_in)``
    (contiguous) → ``(B, C_out, O_y, O_x)``; ``out_blocks`` defaults to the 'valid' size
    ``A − T + 1`` (then, with ``offset = 0``, this is :func:`polyphase_correlate`). A run of ``c``
    consecutive taps is one GEMM ``Z (c·C_out, B·A) = W (c·C_out, C_in) @ X (C_in, B·A)`` over
    every input position of every frame; each tap's block of ``Z`` is then added, shifted, to the
    output (``1/C_in`` of the GEMM's work). Input positions that a tap maps outside the output are
    multiplied and dropped, as the per-tap form multiplies the zero padding. Scratch ≤
    :data:`IM2COL_SCRATCH_ELEMENTS` (at least one tap's block). The forward projector's small
    periods have few output rows per tap (``N²``), which this stacks into one tall matrix.
    """
    B, C_in, A_y, A_x = x.shape
    T_y, T_x, C_out, _ = weight.shape
    O_y, O_x = (A_y - T_y + 1, A_x - T_x + 1) if out_blocks is None else out_blocks
    off_y, off_x = offset
    n_cols = B * A_y * A_x
    X = x.permute(1, 0, 2, 3).reshape(C_in, n_cols)  # (C_in, B·A_y·A_x), a copy
    W = weight.view(T_y * T_x * C_out, C_in)
    T = T_y * T_x
    out = x.new_zeros((C_out, B, max(O_y, 0), max(O_x, 0)))
    max_len = max(1, min(T, IM2COL_SCRATCH_ELEMENTS // max(1, C_out * n_cols)))
    scratch = scratch_buffer(x, max_len * C_out * n_cols)
    compiled = tap_sum_applies(out)
    if compiled:
        from lfdeconv.projector.tapsum import tap_sum_numba

        rows_np = np.asarray(prefix.rows, dtype=np.int64)
        out_np = out.numpy()
    for t0, t1, c in _tap_runs_cached(prefix.cols, max_len):
        n = t1 - t0
        Z = scratch[: n * C_out * n_cols].view(n * C_out, n_cols)
        torch.mm(W[t0 * C_out : t1 * C_out, :c], X[:c], out=Z)
        if compiled:  # one compiled pass adds every tap of the run
            tap_sum_numba(Z.numpy().reshape(n, C_out, B, A_y, A_x), out_np, rows_np, t0, T_x, offset)
            continue
        Z5 = Z.view(n, C_out, B, A_y, A_x)
        for i in range(n):
            t_y, t_x = divmod(t0 + i, T_x)
            r = prefix.rows[t0 + i]
            # input a lands on output p = a + offset − t, kept where 0 ≤ p < O
            ay0, ay1 = max(0, t_y - off_y), min(A_y, O_y + t_y - off_y)
            ax0, ax1 = max(0, t_x - off_x), min(A_x, O_x + t_x - off_x)
            if r == 0 or ay1 <= ay0 or ax1 <= ax0:
                continue
            py, px = ay0 + off_y - t_y, ax0 + off_x - t_x
            out[:r, :, py : py + ay1 - ay0, px : px + ax1 - ax0] += Z5[i, :r, :, ay0:ay1, ax0:ax1]
    return out.permute(1, 0, 2, 3)


def polyphase_correlate(x: torch.Tensor, weight: torch.Tensor, prefix: TapPrefix | None = None,
                        strategy: str = "auto") -> torch.Tensor:
    """Multichannel 2-D cross-correlation (``conv2d`` semantics, 'valid') as tap GEMMs.

    ``x`` ``(B, C_in, A_y + T_y − 1, A_x + T_x − 1)`` and tap-major ``weight``
    ``(T_y, T_x, C_out, C_in)`` → ``(B, C_out, A_y, A_x)``. Equal to
    ``F.conv2d(x, weight.permute(2, 3, 0, 1))``. ``prefix`` (:class:`TapPrefix`) says which
    leading channels of each tap may be nonzero; the rest (exact zeros) are not multiplied.

    ``strategy``: ``"tap"`` runs one GEMM per tap and batch item; each column shift is copied
    once and every row shift of it is a zero-copy strided view. ``"im2col"`` (a weight whose tap
    matrices are stored transposed, as :func:`polyphase_weight`'s back weight) concatenates runs
    of a row's taps along the inner dimension into one GEMM over every frame's columns, for the
    small per-tap GEMMs of small periods and small images. ``"col2im"`` (a contiguous weight, as
    the forward weight) stacks a run of taps' matrices into one tall GEMM over the input's columns
    and adds each tap's block, shifted, to the output (:func:`correlate_col2im`). ``"auto"``
    picks by :func:`choose_strategy`. Differentiable (autograd always takes the per-tap form).
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    B, C_in, Hp, Wp = x.shape
    T_y, T_x, C_out, _ = weight.shape
    A_y, A_x = Hp - T_y + 1, Wp - T_x + 1
    track = torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad)
    if strategy == "auto":
        strategy = choose_strategy(weight, B * A_y * A_x, track)
    if prefix is None or track:  # autograd: every tap in full (the skipped entries are zeros anyway)
        prefix = TapPrefix.full(weight)
    if strategy == "im2col" and not track:
        if not weight.transpose(2, 3).is_contiguous():
            raise ValueError("strategy='im2col' needs a weight whose tap matrices are stored transposed "
                             "(weight.transpose(2, 3).is_contiguous()); use strategy='tap' or 'auto'")
        return _correlate_im2col(x, weight, prefix)
    if strategy == "col2im" and not track:
        if not weight.is_contiguous():
            raise ValueError("strategy='col2im' needs a contiguous (row-major) tap-major weight, as "
                             "polyphase_weight's forward weight; use strategy='tap' or 'auto'")
        return correlate_col2im(x, weight, prefix)
    out = x.new_zeros((B, C_out, A_y * A_x))
    for t_x in range(T_x):
        used = max(prefix.at(t_y, t_x)[1] for t_y in range(T_y))  # input channels any tap of this column reads
        if used == 0:
            continue
        shifted = x[:, :used, :, t_x : t_x + A_x].contiguous()  # (B, used, Hp, A_x)
        flat = shifted.view(B, used, Hp * A_x)
        for t_y in range(T_y):
            r, c = prefix.at(t_y, t_x)
            if r == 0 or c == 0:
                continue
            rows = flat[:, :c, t_y * A_x : (t_y + A_y) * A_x]  # rows t_y .. t_y + A_y − 1, a view
            w = weight[t_y, t_x, :r, :c]
            if track:
                out = out + torch.matmul(w, rows)
            else:  # accumulate in place, one GEMM per batch item (a stride-0 batched GEMM is slow)
                for b in range(B):
                    out[b, :r].addmm_(w, rows[b])
    return out.view(B, C_out, A_y, A_x)


def space_to_depth(x: torch.Tensor, period: tuple[int, int]) -> torch.Tensor:
    """``(B, C, A_y·n_y, A_x·n_x)`` → ``(B, C·n_y·n_x, A_y, A_x)``; channel ``(c, m_y, m_x)`` holds class ``(m_y, m_x)``."""
    B, C, Yp, Xp = x.shape
    n_y, n_x = period
    x = x.reshape(B, C, Yp // n_y, n_y, Xp // n_x, n_x).permute(0, 1, 3, 5, 2, 4)
    return x.reshape(B, C * n_y * n_x, Yp // n_y, Xp // n_x)


def depth_to_space(x: torch.Tensor, period: tuple[int, int]) -> torch.Tensor:
    """Inverse of :func:`space_to_depth`: ``(B, C·n_y·n_x, A_y, A_x)`` → ``(B, C, A_y·n_y, A_x·n_x)``."""
    B, Cc, Ay, Ax = x.shape
    n_y, n_x = period
    C = Cc // (n_y * n_x)
    x = x.reshape(B, C, n_y, n_x, Ay, Ax).permute(0, 1, 4, 2, 5, 3)
    return x.reshape(B, C, Ay * n_y, Ax * n_x)



def polyphase_correlate_adjoint(y: torch.Tensor, weight: torch.Tensor, prefix: TapPrefix | None = None) -> torch.Tensor:
    """The adjoint of :func:`polyphase_correlate` with the same tap-major ``weight`` ``(T_y, T_x, C_out, C_in)``.

    ``y`` ``(B, C_out, A_y, A_x)`` → ``(B, C_in, A_y + T_y − 1, A_x + T_x − 1)``: each tap's
    transposed matrix (a view, never a copy) accumulates into the input window it read. One
    GEMM per tap and batch item, like the forward; ``prefix`` skips the same exact zeros.
    """
    B, C_out, A_y, A_x = y.shape
    T_y, T_x, _, C_in = weight.shape
    if prefix is None:
        prefix = TapPrefix.full(weight)
    Hp = A_y + T_y - 1
    x = y.new_zeros((B, C_in, Hp, A_x + T_x - 1))
    flat = y.reshape(B, C_out, A_y * A_x)
    acc = y.new_empty((B, C_in, Hp * A_x))  # one column shift, all row shifts
    for t_x in range(T_x):
        used = max(prefix.at(t_y, t_x)[1] for t_y in range(T_y))
        if used == 0:
            continue
        acc[:, :used].zero_()
        for t_y in range(T_y):
            r, c = prefix.at(t_y, t_x)
            if r == 0 or c == 0:
                continue
            w_t = weight[t_y, t_x, :r, :c].T
            for b in range(B):
                acc[b, :c, t_y * A_x : (t_y + A_y) * A_x].addmm_(w_t, flat[b, :r])
        x[:, :used, :, t_x : t_x + A_x] += acc[:, :used].view(B, used, Hp, A_x)
    return x
