"""Fused CPU kernels (numba) for the hot paths of the geometry core.

Each kernel has a pure-torch twin in the calling module, which runs on GPU,
under autograd, for float16/bfloat16 (numba has neither) and where numba is
missing; the tests check that both agree bit for bit. The torch versions make
several passes over memory (mask, nonzero, gathers); these read the input once
to count and once to write.

Two things decide their speed here, both measured in ``benchmarks/geometry.py``:

* **Threads.** Work is split into contiguous ranges run on plain Python
  threads (``nogil=True`` kernels), as many as ``torch.get_num_threads()``
  allows, so DataLoader workers (one torch thread each) stay single-threaded.
  numba's own parallel layers are not used: OpenMP is not fork-safe
  (DataLoader workers fork), workqueue is not thread-safe, and TBB clashes
  with the old one Open3D bundles. Threads are started per call, so a forked
  child never inherits a pool.
* **Recycled output memory.** Pages fresh from the OS cost a fault and a
  zero-fill each: for a 16 x 256 x 256 batch that was 3x the kernel itself,
  because glibc hands buffers this large back to the OS on free. Outputs are
  carved from ``BufferPool`` buffers that return to the pool when the
  last tensor viewing them dies.
"""

from __future__ import annotations

import os
import threading
import weakref

import numpy as np
import torch

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; this keeps pcflow importable without it
    numba = None

__all__ = ["BufferPool", "available", "buffer_pool", "splat_pixels", "unproject_valid"]

# Below this much work per thread, starting a thread costs more than it saves.
_MIN_ITEMS_PER_THREAD = 1 << 16


#: dtypes numba compiles for; float16 and bfloat16 (which numpy lacks) take the torch twins.
KERNEL_DTYPES = (torch.float32, torch.float64, torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8,
                 torch.bool)


def available(*tensors: torch.Tensor) -> bool:
    """Whether the fused kernels can serve these tensors (CPU, no autograd, a dtype in
    ``KERNEL_DTYPES``, numba present); if not, callers use the torch twins."""
    return numba is not None and all(
        t.device.type == "cpu" and not t.requires_grad and t.dtype in KERNEL_DTYPES for t in tensors)


def _check_kernel_tensor(name: str, tensor: torch.Tensor, dtypes=KERNEL_DTYPES) -> None:
    """A clear error instead of numba's ``NotImplementedError: float16`` (or torch's on GPU/autograd tensors)."""
    if tensor.dtype not in dtypes:
        names = ", ".join(str(d) for d in dtypes)
        raise ValueError(f"{name} must have dtype in ({names}) for the numba kernels, got {tensor.dtype}: "
                         "call the public function (pcflow.splat_pixels, RGBDFrame.to_points), whose torch "
                         "path takes any float dtype, or cast with .float()")
    if tensor.device.type != "cpu" or tensor.requires_grad:
        raise ValueError(f"{name} must be a CPU tensor without autograd for the numba kernels, got device "
                         f"{tensor.device}, requires_grad={tensor.requires_grad}: call the public function instead")


class BufferPool:
    """Recycles large output buffers of the CPU kernels.

    ``empty(shape, dtype)`` returns an uninitialised array backed by a pooled
    buffer; when every array and tensor viewing it has been freed, the buffer
    goes back to the pool (up to ``max_bytes`` held idle; beyond that it is
    freed). Sizes are rounded up to a quarter power of two so that batches
    whose point counts differ slightly reuse each other's buffers.
    """

    def __init__(self, max_bytes: int = 256 << 20, min_bytes: int = 1 << 20):
        self.max_bytes = max_bytes
        self.min_bytes = min_bytes
        self._idle: dict[int, list[bytearray]] = {}
        self._idle_bytes = 0
        self._lock = threading.Lock()
        # A fork can catch another thread holding the lock; the child starts afresh.
        os.register_at_fork(after_in_child=self._after_fork)

    def _after_fork(self) -> None:
        self._lock = threading.Lock()
        self._idle, self._idle_bytes = {}, 0

    @staticmethod
    def _size_class(nbytes: int) -> int:
        step = 1 << max(nbytes.bit_length() - 3, 0)  # quarter of the power of two below
        return -(-nbytes // step) * step

    def empty(self, shape: tuple[int, ...], dtype) -> np.ndarray:
        dtype = np.dtype(dtype)
        nbytes = int(np.prod(shape)) * dtype.itemsize
        if nbytes < self.min_bytes:  # malloc serves small buffers from memory it keeps anyway
            return np.empty(shape, dtype)
        size = self._size_class(nbytes)
        with self._lock:
            idle = self._idle.get(size)
            raw = idle.pop() if idle else None
            if raw is not None:
                self._idle_bytes -= size
        if raw is None:
            raw = bytearray(size)
        base = np.frombuffer(raw, np.uint8)
        weakref.finalize(base, self._give_back, raw)
        return base[:nbytes].view(dtype).reshape(shape)

    def _give_back(self, raw: bytearray) -> None:
        with self._lock:
            if self._idle_bytes + len(raw) <= self.max_bytes:
                self._idle.setdefault(len(raw), []).append(raw)
                self._idle_bytes += len(raw)

    def clear(self) -> None:
        """Free every idle buffer."""
        with self._lock:
            self._idle.clear()
            self._idle_bytes = 0


buffer_pool = BufferPool()


def _num_threads(items: int, threads: int | None) -> int:
    if threads is None:
        threads = min(torch.get_num_threads(), max(1, items // _MIN_ITEMS_PER_THREAD))
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    return threads


def _run_threads(kernel, argument_lists: list[tuple]) -> list:
    """``kernel(*args)`` for every argument tuple, the first on this thread; their results in order."""
    results: list = [None] * len(argument_lists)

    def run(i):
        results[i] = kernel(*argument_lists[i])

    workers = [threading.Thread(target=run, args=(i,)) for i in range(1, len(argument_lists))]
    for worker in workers:
        worker.start()
    run(0)
    for worker in workers:
        worker.join()
    return results


def _ranges(n: int, parts: int) -> list[tuple[int, int]]:
    bounds = np.linspace(0, n, parts + 1).round().astype(np.int64).tolist()
    return list(zip(bounds[:-1], bounds[1:]))


if numba is not None:

    @numba.njit(cache=True, nogil=True)
    def _count_valid(depth, start, stop):
        count = 0
        for q in range(start, stop):
            count += depth[q] > 0
        return count

    @numba.njit(cache=True, nogil=True)
    def _fill_valid(depth, hw, start, stop, rays, rays_per_image, rgb, slot, slot_end,
                    positions, colors, batch_idx, pixel_idx):
        # Branch-free: every pixel of [start, stop) is written at `slot`, which
        # advances only for valid ones, so the next pixel overwrites an invalid
        # one; randomly invalid pixels would otherwise mispredict a branch. Past
        # the range's last valid pixel the writes go to the scratch row at the
        # end, which keeps them out of the next thread's range.
        scratch = positions.shape[0] - 1
        with_colors = colors.shape[0] > 0
        for b in range(start // hw, (stop - 1) // hw + 1):
            ray_offset = b * hw if rays_per_image else 0
            for p in range(max(start - b * hw, 0), min(stop - b * hw, hw)):
                d = depth[b * hw + p]
                r = ray_offset + p
                s = slot if slot < slot_end else scratch
                positions[s, 0] = d * rays[r, 0]
                positions[s, 1] = d * rays[r, 1]
                positions[s, 2] = d * rays[r, 2]
                if with_colors:
                    colors[s, 0] = rgb[b, 0, p]
                    colors[s, 1] = rgb[b, 1, p]
                    colors[s, 2] = rgb[b, 2, p]
                batch_idx[s] = b
                pixel_idx[s] = p
                slot += d > 0

    @numba.njit(cache=True, nogil=True)
    def _splat(values, batch_idx, pixel_idx, start, stop, image_start, image_stop, fill_images, fill, image, mask):
        # Writes the points of [start, stop) that belong to images
        # [image_start, image_stop) (first filled, if fill_images); returns how
        # many points it skipped (outside those images or out of range).
        hw = mask.shape[1]
        if fill_images:
            for b in range(image_start, image_stop):
                image[b] = fill
                mask[b] = False
        channels = values.shape[1]
        flat_image, flat_mask = image.reshape(-1), mask.reshape(-1)
        num_images = image_stop - image_start
        skipped = 0
        for k in range(start, stop):
            b = batch_idx[k] - image_start
            p = pixel_idx[k]
            if np.uint64(b) >= np.uint64(num_images) or np.uint64(p) >= np.uint64(hw):  # unsigned: catches < 0 too
                skipped += 1
                continue
            b += image_start
            first = b * channels * hw + p
            for c in range(channels):
                flat_image[first + c * hw] = values[k, c]
            flat_mask[b * hw + p] = True
        return skipped


def splat_pixels(
    values: torch.Tensor, batch_idx: torch.Tensor, pixel_idx: torch.Tensor, batch_size: int, height: int, width: int,
    fill: float, threads: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(P, C)`` values into ``(B, C, H, W)`` at ``(batch_idx, pixel_idx)``, and the ``(B, 1, H, W)`` hit mask.

    ``threads`` defaults to ``torch.get_num_threads()`` (fewer for small
    inputs). Raises ``ValueError`` if an index is out of range (checked in the
    same pass).
    """
    _check_kernel_tensor("values", values)
    _check_kernel_tensor("batch_idx", batch_idx, (torch.int64,))
    _check_kernel_tensor("pixel_idx", pixel_idx, (torch.int64,))
    P, C = values.shape
    values_np = values.detach().numpy()  # strided is fine (e.g. positions[:, 2:]): the kernel reads it in place
    b_np, p_np = batch_idx.contiguous().numpy(), pixel_idx.contiguous().numpy()
    image = buffer_pool.empty((batch_size, C, height * width), values_np.dtype)
    mask = buffer_pool.empty((batch_size, height * width), np.bool_)
    fill = values_np.dtype.type(fill)
    # Each thread owns whole images, so no two threads write one pixel; the
    # points of its images are found by bisection, assuming batch_idx sorted.
    image_ranges = _ranges(batch_size, min(_num_threads(P + image.size, threads), batch_size))
    point_bounds = np.searchsorted(b_np, [start for start, _ in image_ranges] + [batch_size]).tolist()
    point_bounds[0], point_bounds[-1] = 0, P
    skipped = _run_threads(_splat, [(values_np, b_np, p_np, point_bounds[i], point_bounds[i + 1], *images, True,
                                     fill, image, mask) for i, images in enumerate(image_ranges)])
    bad = sum(skipped)
    if bad and len(image_ranges) > 1:  # batch_idx unsorted (or out of range): one sequential pass decides
        bad = _splat(values_np, b_np, p_np, 0, P, 0, batch_size, False, fill, image, mask)
    if bad:
        raise ValueError(f"{bad} batch_idx/pixel_idx pairs out of range for {batch_size} images of {height}x{width}")
    return (torch.from_numpy(image).view(batch_size, C, height, width),
            torch.from_numpy(mask).view(batch_size, 1, height, width))


def unproject_valid(
    depth: torch.Tensor, rays: torch.Tensor, rgb: torch.Tensor | None, threads: int | None = None
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor]:
    """Points of every pixel with depth > 0, in row-major order per image.

    Args:
        depth: ``(B, 1, H, W)`` float32 or float64, CPU.
        rays: ``(H*W, 3)`` shared or ``(B*H*W, 3)`` per-image rays ``K^-1 [u v 1]``, depth's dtype.
        rgb: ``(B, 3, H, W)`` colours to gather, or ``None``.
        threads: defaults to ``torch.get_num_threads()`` (fewer for small frames).

    Returns:
        positions ``(P, 3)``, colors ``(P, 3)`` or ``None``, batch_idx ``(P,)``, pixel_idx ``(P,)``.
    """
    float_dtypes = (torch.float32, torch.float64)
    _check_kernel_tensor("depth", depth, float_dtypes)
    _check_kernel_tensor("rays", rays, (depth.dtype,))
    if rgb is not None:
        _check_kernel_tensor("rgb", rgb, float_dtypes)
    B, _, H, W = depth.shape
    flat_depth = depth.detach().contiguous().numpy().reshape(-1)
    ranges = _ranges(flat_depth.size, _num_threads(flat_depth.size, threads))
    counts = _run_threads(_count_valid, [(flat_depth, *r) for r in ranges])
    slots = np.concatenate([[0], np.cumsum(counts)]).tolist()
    P = slots[-1]
    dtype = flat_depth.dtype
    rows = P + 1  # the last row is the scratch row of _fill_valid
    positions = buffer_pool.empty((rows, 3), dtype)
    colors = buffer_pool.empty((rows, 3), rgb.numpy().dtype) if rgb is not None else np.empty((0, 3), dtype)
    rgb_np = rgb.detach().contiguous().numpy().reshape(B, 3, H * W) if rgb is not None else np.empty((0, 3, 0), dtype)
    batch_idx = buffer_pool.empty((rows,), np.int64)
    pixel_idx = buffer_pool.empty((rows,), np.int64)
    rays_np, rays_per_image = rays.contiguous().numpy(), rays.shape[0] != H * W
    _run_threads(_fill_valid, [(flat_depth, H * W, start, stop, rays_np, rays_per_image, rgb_np, slots[i], slots[i + 1],
                                positions, colors, batch_idx, pixel_idx)
                               for i, (start, stop) in enumerate(ranges)])
    return (torch.from_numpy(positions[:P]), torch.from_numpy(colors[:P]) if rgb is not None else None,
            torch.from_numpy(batch_idx[:P]), torch.from_numpy(pixel_idx[:P]))
