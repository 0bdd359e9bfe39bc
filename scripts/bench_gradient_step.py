"""Speed and memory of one gradient step: the projector's autograd pair against autograd of the tap loop.

One step is what :class:`lfdeconv.GradientReconstruction` does per optimizer iteration: the
objective (Poisson NLL through ``μ = A g + b``) and its backward pass. Two ways to get the
gradient, measured in the same run on the same projector:

* **pair** (the default): the VJP of ``project`` is ``backproject`` with the exact ``Ht``, the
  same kernels as Richardson–Lucy; nothing is kept for the backward pass but the weights.
* **plain**: autograd differentiates the polyphase tap loop itself: the backward pass runs the
  transposed GEMM of every tap and scatters each result into a full-size gradient of the
  shifted input (slice and view backward), then undoes the padding and the space-to-depth.

Reports the best wall time of a step, the bytes autograd keeps for the backward pass beyond the
tensors that exist anyway (the weights, the data, the latent; counted by ``saved_tensors_hooks``,
unique storages; with weights that do not require grad neither path keeps a shifted copy of the
input, since the VJP of ``w @ x`` needs only ``w``), the memory peak of a step above its start (on CPU
the bytes in use by ``malloc``, sampled every millisecond from glibc's ``mallinfo2``: unlike the
RSS it sees memory that reuses pages freed earlier; on CUDA the allocator's peak), the ratios
plain / pair, and the largest relative difference of the two gradients.

    python scripts/bench_gradient_step.py                       # 5 depths, 15² classes, 61² kernels, 300² image
    python scripts/bench_gradient_step.py --kernel 181 --image 495 --nz 7
"""
from __future__ import annotations

import argparse
import ctypes
import gc

import torch

from _benchutil import PeakSampler, best_time

import lfdeconv


def saved_bytes(step, existing: set[int]) -> int:
    """Bytes of the distinct storages autograd saves for the backward pass of ``step()``'s graph,
    leaving out the storages whose ``data_ptr`` is in ``existing`` (tensors that are there anyway)."""
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        if storage.data_ptr() not in existing:
            seen[storage.data_ptr()] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = step(backward=False)
    del loss
    return sum(seen.values())


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]


class PeakHeap(PeakSampler):
    """``.peak``: the most bytes ``malloc`` had handed out (glibc), sampled every ms, above the start."""

    interval = 0.001

    def __init__(self) -> None:
        self._libc = ctypes.CDLL("libc.so.6")
        self._libc.mallinfo2.restype = _MallInfo2

    def read(self) -> int:
        m = self._libc.mallinfo2()
        return int(m.uordblks + m.hblkhd)

    def __exit__(self, *exc) -> None:
        super().__exit__(*exc)
        self.peak -= self.start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nz", type=int, default=5)
    p.add_argument("--period", type=int, default=15)
    p.add_argument("--kernel", type=int, default=61)
    p.add_argument("--image", type=int, default=300)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(0)
    H = torch.rand((args.nz, args.period, args.period, args.kernel, args.kernel), generator=gen)
    P = lfdeconv.LightFieldProjector(H, background=1.0).to(device)
    truth = torch.rand((args.nz, args.image, args.image), generator=gen).to(device)
    with torch.no_grad():
        image = torch.poisson(P(truth)).clamp(min=0)
    model = lfdeconv.GradientReconstruction(P, image)
    plain_pair = P._adjoint_pair  # the switch between the two gradient paths

    def make_step(mode: str):
        def step(backward: bool = True):
            P._adjoint_pair = plain_pair if mode == "pair" else (lambda: None)
            try:
                model.zero_grad(set_to_none=True)
                total = model.objective().total
                if backward:
                    total.backward()
                    return model.latent.grad
                return total
            finally:
                P._adjoint_pair = plain_pair

        return step

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    results = {}
    for mode in ("pair", "plain"):
        step = make_step(mode)
        step()  # warm-up
        sync()
        seconds = best_time(lambda: (step(), sync()), args.repeats)
        existing = {t.untyped_storage().data_ptr() for m in (P, model) for t in (*m.buffers(), *m.parameters())}
        kept = saved_bytes(step, existing)
        gc.collect()
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
            grad = step().detach().clone()
            sync()
            peak = torch.cuda.max_memory_allocated() - base
        else:
            with PeakHeap() as heap:
                grad = step()
            grad = grad.detach().clone()
            peak = heap.peak
        results[mode] = (seconds, kept, peak, grad)

    (t_pair, kept_pair, peak_pair, g_pair), (t_plain, kept_plain, peak_plain, g_plain) = results["pair"], results["plain"]
    diff = float((g_pair - g_plain).abs().max() / g_plain.abs().max())
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"torch {torch.__version__}, {where}; PSF {tuple(H.shape)}, image {args.image}², float32, Poisson objective")
    peak_name = "peak allocated above start (MiB)" if device.type == "cuda" else "heap peak above start (MiB)"
    print(f"| gradient | step (s) | kept for backward (MiB) | {peak_name} |")
    print("|---|---|---|---|")
    for name, (t, kept, peak) in (("pair (VJP = exact backproject)", (t_pair, kept_pair, peak_pair)),
                                  ("plain (autograd of the tap loop)", (t_plain, kept_plain, peak_plain))):
        print(f"| {name} | {t:.3f} | {kept / 2**20:.1f} | {peak / 2**20:.1f} |")
    print(f"plain / pair: time {t_plain / t_pair:.2f}×, peak {peak_plain / max(peak_pair, 1):.2f}×")
    print(f"largest gradient difference, relative to the largest entry: {diff:.1e}")


if __name__ == "__main__":
    main()
