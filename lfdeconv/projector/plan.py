"""Per-depth kernel support: which depths reach which polyphase taps, so the GEMMs skip exact zeros.

:func:`depth_plan` orders the depths by how many taps they reach and gives each tap the
prefix of channels that may be nonzero (:class:`TapPrefix`), for the forward and the back weight.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from lfdeconv.core.voxel_grid import VoxelGrid
from lfdeconv.projector.taps import AxisTaps, axis_kernel_index, grid_taps, native_grid


@dataclass(frozen=True)
class TapPrefix:
    """Which part of each tap's ``(C_out, C_in)`` matrix of a tap-major weight may be nonzero.

    For tap ``(t_y, t_x)`` only the leading ``rows[i]`` output channels and ``cols[i]`` input
    channels (``i = t_y·T_x + t_x``) can hold nonzero weights; every other entry is an exact zero,
    so the GEMMs skip them (0 skips the tap). A superset of the nonzeros is always exact.
    """

    shape: tuple[int, int]
    rows: tuple[int, ...]
    cols: tuple[int, ...]

    def at(self, t_y: int, t_x: int) -> tuple[int, int]:
        """``(rows, cols)`` of the GEMM at tap ``(t_y, t_x)``: the active prefix of output and input channels."""
        i = t_y * self.shape[1] + t_x
        return self.rows[i], self.cols[i]

    def macs_per_column(self) -> int:
        """Multiply–accumulates per output column (one output block of one frame) of the GEMMs that run."""
        return sum(r * c for r, c in zip(self.rows, self.cols))

    @staticmethod
    def full(weight: torch.Tensor) -> "TapPrefix":
        """No skipping: every tap, every channel."""
        T_y, T_x, C_out, C_in = weight.shape
        return TapPrefix((T_y, T_x), (C_out,) * (T_y * T_x), (C_in,) * (T_y * T_x))


@dataclass(frozen=True)
class DepthPlan:
    """Per-depth kernel support of a projector's weights (exact: only exact zeros are skipped).

    ``order[j]`` is the depth held in depth slot ``j`` of the weights' channels: depths sorted by
    how many taps they reach, most first, so that at every tap the depths with any nonzero weight
    are a prefix of the slots. ``forward`` is the :class:`TapPrefix` of the forward weight
    (depths in the input channels) and ``back`` that of the back weight (depths in the output
    channels; ``None`` without one). Built by :func:`depth_plan`.
    """

    order: tuple[int, ...]
    forward: TapPrefix
    back: TapPrefix | None = None

    @property
    def identity(self) -> bool:
        """True where the depth slots keep the volume's depth order (a dense PSF)."""
        return self.order == tuple(range(len(self.order)))

    def to_slots(self, volume: torch.Tensor) -> torch.Tensor:
        """``(B, n_z, …)`` with depth ``z`` at index ``z`` → depth ``order[j]`` at index ``j``."""
        if self.identity:
            return volume
        return volume.index_select(1, torch.tensor(self.order, device=volume.device))

    def from_slots(self, volume: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`to_slots`."""
        if self.identity:
            return volume
        inverse = [0] * len(self.order)
        for j, z in enumerate(self.order):
            inverse[z] = j
        return volume.index_select(1, torch.tensor(inverse, device=volume.device))


def depth_tap_support(K: torch.Tensor, grid: VoxelGrid | None = None, *, forward: bool = True,
                      flush_below: float = 0.0) -> torch.Tensor:
    """``active[z, t_y, t_x]``: whether depth ``z`` of ``K`` has any nonzero weight at polyphase tap ``(t_y, t_x)``.

    ``K`` ``(n_z, c_y, c_x, n_t, n_s)`` is ``H`` (``forward``) or ``Ht``. Per depth, the union
    over classes of the nonzero kernel pixels (one min/max pass over ``K[z]``, no full-size
    temporaries; about one copy of ``K[z]`` in time) is mapped through the two axis index tables: a tap is active where some output
    and input class pair reads a nonzero pixel. Exact up to that union (a superset of the true
    support, never a subset). ``flush_below > 0``: entries of magnitude below it count as zeros,
    for weights whose subnormals are set to zero (:class:`~lfdeconv.LightFieldProjector` passes the
    dtype's smallest normal number), so that such a PSF gets the plan of its flushed self.
    Returns a bool tensor ``(n_z, T_y, T_x)`` on the CPU.
    """
    n_z, c_y, c_x, n_t, n_s = K.shape
    grid = native_grid(K) if grid is None else grid
    ty, tx = grid_taps(grid, (n_t, n_s), forward=forward)

    def reads(taps: AxisTaps, k: int) -> torch.Tensor:  # (T, k): tap t reads kernel index j for some classes
        idx = axis_kernel_index(taps).permute(2, 0, 1).reshape(taps.n_taps, -1)
        r = torch.zeros(taps.n_taps, k + 1, dtype=torch.float64)
        r.scatter_(1, idx, 1.0)
        return r[:, :k]

    Ry, Rx = reads(ty, n_t), reads(tx, n_s)
    Kd = K.detach()
    active = torch.empty((n_z, ty.n_taps, tx.n_taps), dtype=torch.bool)
    for z in range(n_z):
        flat = Kd[z].reshape(c_y * c_x, n_t * n_s)  # amax and amin: together 3.6x faster than aminmax here
        if flush_below > 0:  # entries below it count as the zeros they become in the weights
            support = (flat.amax(0) >= flush_below) | (flat.amin(0) <= -flush_below)
        else:
            support = (flat.amax(0) != 0) | (flat.amin(0) != 0)
        support = support.view(n_t, n_s).to("cpu", torch.float64)
        active[z] = (Ry @ support @ Rx.T) > 0
    return active


def depth_plan(H: torch.Tensor, grid: VoxelGrid | None = None, Ht: torch.Tensor | None = None, *,
               flush_below: float = 0.0) -> DepthPlan:
    """The :class:`DepthPlan` of ``H`` (and of its transpose ``Ht`` for a back weight), from their supports.

    Depth slots are sorted by the number of taps each depth reaches (descending, stable, so a PSF
    whose depths all reach every tap keeps ``order = 0 … n_z − 1``); a tap's prefix is one more than
    the highest slot active there. Cost: one min/max pass over ``H`` (and ``Ht``). ``flush_below``:
    see :func:`depth_tap_support`.
    """
    n_z, c_y, c_x = (int(n) for n in H.shape[:3])
    grid = native_grid(H) if grid is None else grid
    active = depth_tap_support(H, grid, forward=True, flush_below=flush_below)
    reach = active.flatten(1).sum(1)
    order = sorted(range(n_z), key=lambda z: -int(reach[z]))
    rank = torch.empty(n_z, dtype=torch.int64)
    rank[torch.tensor(order)] = torch.arange(n_z)

    def prefix(act: torch.Tensor) -> torch.Tensor:  # (T_y·T_x,) active depth slots per tap
        slots = torch.where(act, rank.view(-1, 1, 1) + 1, torch.zeros((), dtype=torch.int64))
        return slots.amax(0).flatten()

    n_pix = grid.period[0] * grid.period[1]
    n_vox = c_y * c_x
    p = prefix(active)
    shape = (int(active.shape[1]), int(active.shape[2]))
    fwd = TapPrefix(shape, tuple(n_pix * int(v > 0) for v in p), tuple(int(v) * n_vox for v in p))
    back = None
    if Ht is not None:
        act_b = depth_tap_support(Ht, grid, forward=False, flush_below=flush_below)
        pb = prefix(act_b)
        back = TapPrefix((int(act_b.shape[1]), int(act_b.shape[2])), tuple(int(v) * n_vox for v in pb),
                         tuple(n_pix * int(v > 0) for v in pb))
    return DepthPlan(tuple(order), fwd, back)
