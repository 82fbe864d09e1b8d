"""Host side of the grid math the three grids share (kernels/grid.py): the grid box and resolution read
back from the device, cell sizes, the planes a grid declares, and int64-checked sizes.

Every size a grid build allocates is checked here as a Python int before the allocation: an int32
scan total that wrapped would otherwise size a tiny array that the next kernel writes past."""

import numpy as np
import warp as wp

from .kernels import grid as G
from .params import BudgetError

I32_MAX = 2**31 - 1


class GridSizeError(BudgetError):
    """A grid too large for its int32 indices: a BudgetError (ValueError and MemoryError) like a build
    over its memory budget, naming the parameter to lower."""


def check_size(kind: str, what: str, count: int, lower: str, limit: int = I32_MAX) -> int:
    """count (a Python int) if it is <= limit, else GridSizeError naming the parameter(s) to lower."""
    count = int(count)
    if count > limit:
        raise GridSizeError(f"{kind}: {count} {what} overflow the int32 indices (at most {limit}); lower {lower}")
    return count


def checked_scan(counts: wp.array, offsets: wp.array, n: int, bound: int, kind: str, what: str, lower: str,
                 limit: int = I32_MAX) -> int:
    """Exclusive scan of the int32 counts[:n] into offsets[:n] (or [:n + 1] when both hold n + 1
    entries and counts[n] == 0); returns the total as a Python int. ``bound`` is an upper bound of the
    total (e.g. n * the largest count): where it passes ``limit`` the total is first summed in int64
    on the device and checked, so a wrapped scan never sizes an array."""
    if bound > limit:
        total = wp.zeros(1, dtype=wp.int64, device=counts.device)
        wp.launch(G.sum_counts, n, [counts, total], device=counts.device)
        check_size(kind, what, int(total.numpy()[0]), lower, limit)
    wp.utils.array_scan(counts, offsets, inclusive=False)
    if n == 0:
        return 0
    return int(offsets[n - 1 : n].numpy()[0]) + int(counts[n - 1 : n].numpy()[0])


def grid_setup(verts: wp.array, target: float, max_res: int):
    """The scene's grid box and Cleary resolution, computed on the device (kernels/grid.py: the box of
    the triangles, padded; res = floor(ext * cbrt(target / volume)) with thin axes pinned to 1, at most
    max_res per axis) and read back: (lo float32[3], hi float32[3], res int64[3])."""
    dev = verts.device
    box = wp.array(np.array([np.inf] * 3 + [-np.inf] * 3, np.float32), dtype=float, device=dev)
    wp.launch(G.scene_bounds, verts.shape[0] // 3, [verts, box], device=dev)
    out_box = wp.empty(6, dtype=float, device=dev)
    out_res = wp.empty(3, dtype=int, device=dev)
    wp.launch(G.grid_setup, 1, [box, float(target), int(min(max_res, I32_MAX)), out_box, out_res], device=dev)
    b = out_box.numpy()
    return b[:3].copy(), b[3:].copy(), out_res.numpy().astype(np.int64)


def cell_sizes(lo, hi, res):
    """(cell size, its reciprocal) per axis, float32: (hi - lo) / res rounded once from float64, and
    the reciprocal of that float32 size rounded once."""
    size = ((np.asarray(hi, np.float64) - np.asarray(lo, np.float64)) / np.asarray(res, np.float64)).astype(np.float32)
    return size, (1.0 / size.astype(np.float64)).astype(np.float32)


def grid_planes(origin, cell_size, res, max_per_axis=64):
    """[x, y, z] float32 arrays: plane i of each axis = float32(origin) + float32(i) * float32(size),
    rounded after the product and after the sum like geometry.grid_plane (the trace kernel compiles
    without FMA contraction). A subset of at most max_per_axis indices per axis, ends included."""
    out = []
    for k in range(3):
        n = int(res[k])
        idx = np.arange(n + 1)
        if n + 1 > max_per_axis:
            idx = np.unique(np.linspace(0, n, max_per_axis).round().astype(np.int64))
        o = np.float32(origin[k])
        s = np.float32(cell_size[k])
        out.append((o + idx.astype(np.float32) * s).astype(np.float32))
    return out
