"""uniform_grid: one regular grid over the scene box, traversed by 3D-DDA (lecture: "Regular 3D Grids")."""

import math
import time

import numpy as np
import warp as wp

from .kernels import uniform_grid as K

from .accel import Accel, register

# bytes per cell (vec2i range), per reference (int32 prim id), per triangle (3 vec3)
CELL_BYTES = 8
REF_BYTES = 4
TRI_BYTES = 36
# the radix sort holds keys + values at twice the count while it runs
SORT_BYTES_PER_REF = 16


def grid_resolution(extent, num_tris: int, density: float, max_resolution: int):
    """Cells ~= density * num_tris, cells as close to cubes as the box allows. Axes that would get
    less than one cube-sized cell (flat or thin scenes) get resolution 1 and the cube size is
    re-derived from the other axes, so a flat scene still gets density * N cells in its plane."""
    ext = np.asarray(extent, dtype=np.float64)
    target = max(1.0, density * num_tris)
    res = np.ones(3, dtype=np.int64)
    active = [k for k in range(3) if ext[k] > 0.0]
    while active:
        side = (np.prod(ext[active]) / target) ** (1.0 / len(active))
        thin = [k for k in active if ext[k] < side]
        if not thin:
            for k in active:
                res[k] = max(1, int(round(ext[k] / side)))
            break
        active = [k for k in active if k not in thin]
    return np.minimum(res, max_resolution)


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


@register("uniform_grid")
class UniformGridAccel(Accel):
    handle_type = K.UniformGrid
    closest_fn = K.uniform_grid_closest_hit
    any_fn = K.uniform_grid_any_hit

    @classmethod
    def defaults(cls):
        return {
            # lambda: cells ~= density * triangles. Measured single-thread against warp_mesh on camera rays:
            # 3-5 best on dabrovic_sponza and the teapot; 2-3 on large, mostly empty scenes.
            "density": 3.0,
            "max_resolution": 4096,  # per axis
            "max_memory_bytes": 4 * 2**30,  # structure arrays plus the sort's temporary buffers
            # per-ray direct-mapped cache of tested prim ids: 1-3% faster on the teapot and sponza
            "mailbox": True,
        }

    @classmethod
    def variants(cls):
        """Every option that changes which traversal code runs: the per-ray mailbox."""
        return [("default", {}), ("mailbox=off", {"mailbox": False})]

    def planes(self, max_per_axis: int = 64):
        """Cell planes per axis as the traversal computes them (geometry.grid_plane in float32:
        lo + float(i) * cell_size, two roundings, no FMA), at most max_per_axis per axis (evenly
        spread, both grid box faces included)."""
        return grid_planes(self._lo, self._size, self._res, max_per_axis)

    def _check_params(self):
        super()._check_params()
        dens = self.param("density")
        if isinstance(dens, bool) or not isinstance(dens, (int, float, np.integer, np.floating)):
            raise TypeError(f"uniform_grid: density must be a number, got {type(dens).__name__}")
        if not (math.isfinite(dens) and dens > 0.0):
            raise ValueError(f"uniform_grid: density must be a positive finite number, got {dens!r}")
        mres = self.param("max_resolution")
        if isinstance(mres, bool) or not isinstance(mres, (int, np.integer)):
            raise TypeError(f"uniform_grid: max_resolution must be an int, got {type(mres).__name__}")
        if not (1 <= mres <= 1 << 20):
            raise ValueError(f"uniform_grid: max_resolution must be in [1, 2**20], got {mres}")
        mem = self.param("max_memory_bytes")
        if isinstance(mem, bool) or not isinstance(mem, (int, float, np.integer)):
            raise TypeError(f"uniform_grid: max_memory_bytes must be a number, got {type(mem).__name__}")
        if not mem > 0:
            raise ValueError(f"uniform_grid: max_memory_bytes must be positive, got {mem!r}")
        mb = self.param("mailbox")
        if not isinstance(mb, (bool, np.bool_, int)) or mb not in (0, 1):
            raise TypeError(f"uniform_grid: mailbox must be a bool, got {mb!r}")

    def _geometry(self):
        """Grid box and resolution on the host (numpy); raises ValueError before any launch when the
        cells alone would exceed the memory budget."""
        dens = self.param("density")
        mem = self.param("max_memory_bytes")

        v = self.scene.vertices
        used = np.zeros(v.shape[0], bool)
        used[self.scene.faces.reshape(-1)] = True
        if not used.all():  # bounds of the triangles, not of stray vertices
            v = v[used]
        lo = v.min(axis=0).astype(np.float64)
        hi = v.max(axis=0).astype(np.float64)
        ext = hi - lo
        mag = float(max(np.abs(lo).max(), np.abs(hi).max()))
        # pad: keeps every triangle strictly inside plane 0 .. plane res despite float32 rounding, and
        # gives a flat axis a nonzero thickness
        pad = max(1e-5 * float(ext.max()), 1e-6 * mag, 1e-30)
        lo -= pad
        hi += pad
        n = self.scene.num_triangles
        res = grid_resolution(hi - lo, n, float(dens), int(self.param("max_resolution")))
        cells = int(np.prod(res))
        if cells >= 2**31:
            raise ValueError(f"uniform_grid: {cells} cells overflow int32 cell indices; lower density or max_resolution")
        least = cells * CELL_BYTES + n * (TRI_BYTES + REF_BYTES + SORT_BYTES_PER_REF)
        if least > mem:
            raise ValueError(
                f"uniform_grid: density={dens} gives {cells} cells ({tuple(int(r) for r in res)}), needing at least "
                f"{least} bytes > max_memory_bytes={mem}; lower density or raise max_memory_bytes")
        self._lo = lo.astype(np.float32)
        self._res = res
        self._size = ((hi - lo) / res).astype(np.float32)

    def _modules(self):
        return [K]

    def _build(self):
        dev = self.device
        n = self.scene.num_triangles
        t0 = time.perf_counter()
        self._geometry()
        passes = {"geometry": time.perf_counter() - t0}
        res = self._res
        cells = int(np.prod(res))
        lo = wp.vec3(*self._lo.tolist())
        size = wp.vec3(*self._size.tolist())
        inv_size = wp.vec3(*(1.0 / self._size.astype(np.float64)).astype(np.float32).tolist())
        resv = wp.vec3i(*[int(r) for r in res])

        def timed(name, fn):
            t = time.perf_counter()
            out = fn()
            wp.synchronize_device(dev)
            passes[name] = time.perf_counter() - t
            return out

        tris = timed("triangles", self.triangles)
        verts = self.scene.tri_verts_array(dev)  # (v0, v1, v2) whatever the triangle test's layout

        counts = wp.zeros(n + 1, dtype=wp.int32, device=dev)  # last entry 0: the scan's end is the total
        total = wp.zeros(1, dtype=wp.int64, device=dev)
        timed("count", lambda: wp.launch(K.count_refs, n, [verts, lo, size, inv_size, resv, counts, total], device=dev))
        offsets = wp.empty(n + 1, dtype=wp.int32, device=dev)
        timed("scan", lambda: wp.utils.array_scan(counts, offsets, inclusive=False))
        refs_n = int(total.numpy()[0])

        mem = self.param("max_memory_bytes")
        need = cells * CELL_BYTES + refs_n * REF_BYTES + n * TRI_BYTES
        if refs_n >= 2**30:
            raise ValueError(f"uniform_grid: {refs_n} references overflow the int32 sort; lower density")
        if need + refs_n * SORT_BYTES_PER_REF > mem:
            raise ValueError(
                f"uniform_grid: density={self.param('density')} needs {need} bytes ({refs_n} references) plus "
                f"{refs_n * SORT_BYTES_PER_REF} for sorting > max_memory_bytes={mem}; lower density")

        cap = 2 * max(refs_n, 1)
        keys = wp.empty(cap, dtype=wp.int32, device=dev)
        values = wp.empty(cap, dtype=wp.int32, device=dev)
        timed("emit", lambda: wp.launch(K.emit_refs, n, [verts, lo, size, inv_size, resv, offsets, keys, values], device=dev))
        end_bit = max(1, int(cells - 1).bit_length())
        if refs_n > 0:
            timed("sort", lambda: wp.utils.radix_sort_pairs(keys, values, refs_n, 0, end_bit))
        ranges = wp.zeros(cells, dtype=wp.vec2i, device=dev)
        timed("ranges", lambda: wp.launch(K.cell_ranges, refs_n, [keys, refs_n, ranges], device=dev))
        refs = wp.empty(max(refs_n, 1), dtype=wp.int32, device=dev)
        timed("refs", lambda: wp.copy(refs, values, count=refs_n) if refs_n else None)
        del keys, values, counts, offsets, total

        self.arrays["ranges"] = ranges
        self.arrays["refs"] = refs
        g = K.UniformGrid()
        g.tris = tris
        g.ranges = ranges
        g.refs = refs
        g.lo = lo
        g.cell_size = size
        g.inv_cell_size = inv_size
        g.res = resv
        g.max_steps = int(res.sum()) + 1
        g.mailbox = 1 if self.param("mailbox") else 0
        self.handle = g
        self.stats.update(
            density=float(self.param("density")),
            resolution=tuple(int(r) for r in res),
            cells=cells,
            references=refs_n,
            refs_per_triangle=refs_n / max(n, 1),
            mailbox=bool(self.param("mailbox")),
            grid_lo=tuple(float(x) for x in self._lo),
            cell_size=tuple(float(x) for x in self._size),
            pass_seconds=passes,
        )
