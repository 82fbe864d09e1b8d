"""The Accel base class (build, trace, stats, handle) and the registry of structure kinds."""


import time
import weakref
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import warp as wp

from . import parallel
from .scene import Scene

_REGISTRY: dict[str, type] = {}


def register(kind: str):
    """Class decorator: makes a structure available as ``wa.build(scene, kind)``."""

    def deco(cls):
        cls.kind = kind
        _REGISTRY[kind] = cls
        return cls

    return deco


def kinds() -> list[str]:
    """Registered structure kinds, reference first."""
    order = ["warp_mesh", "brute_force", "uniform_grid", "two_level_grid", "irregular_grid", "bvh", "kdtree"]
    known = [k for k in order if k in _REGISTRY]
    return known + sorted(k for k in _REGISTRY if k not in order)


def build(scene: Scene, kind: str, device=None, **params) -> "Accel":
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a warp_accel.Scene, got {type(scene).__name__}")
    if kind not in _REGISTRY:
        raise ValueError(f"unknown structure kind {kind!r}; known: {', '.join(kinds())}")
    return _REGISTRY[kind](scene, device=device, **params)


@dataclass
class Hits:
    """Per-ray results as numpy arrays: t (+inf on a miss), prim (-1 on a miss), u, v, cost (node/cell
    visits + triangle tests), tests (triangle tests; visits = cost - tests)."""

    t: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    cost: np.ndarray
    tests: np.ndarray = None
    normal: np.ndarray = None  # (..., 3) unit geometric normal; only when asked (fields=)
    point: np.ndarray = None  # (..., 3) hit point on the triangle, from the barycentrics
    geom_id: np.ndarray = None  # mesh id of the hit triangle (scene.mesh_ids), -1 on a miss
    capped: int = 0  # rays whose traversal reached a step cap (a safety bound; never expected)

    @property
    def visits(self):
        """Node or cell visits per ray (numpy)."""
        cost = self.cost.numpy() if isinstance(self.cost, wp.array) else np.asarray(self.cost)
        tests = 0 if self.tests is None else (self.tests.numpy() if isinstance(self.tests, wp.array)
                                             else np.asarray(self.tests))
        return cost - tests

    def __len__(self):
        return len(self.t)

    @property
    def hit(self):
        """True where the ray hit (a warp_mesh any-hit reports prim = -2: hit, face unknown); the
        same kind as the fields (for wp.arrays: a bool wp.array on their device, computed via host)."""
        if isinstance(self.prim, wp.array):
            return wp.array(self.prim.numpy() != -1, dtype=wp.bool, device=self.prim.device)
        return self.prim != -1


INTERLEAVE_BLOCK = wp.constant(64)


def make_trace_kernel(handle_type, closest_fn, any_fn, with_instance=False):
    """One batch kernel per structure: ray i of the (sub)range calls the structure's query. With
    ``with_instance`` the query returns an InstanceHit and its instance index goes to
    ``out.instance`` (otherwise that array is never touched)."""
    from .kernels.geometry import Hit, direction_scale  # noqa: F401  (kernel closure needs the type importable)
    from .kernels.geometry import HitArrays, RayBatch, ray_interval, record_bad_ray, store_hit

    WITH_INSTANCE = bool(with_instance)

    # fuse_fp off: FMA contraction would round the two edge functions of a shared edge differently,
    # which breaks the watertight test (no speed difference measured on CPU).
    # no backward pass: nothing differentiates through a query, and its generated gradient code
    # cost a third of the trace kernels' compile time (measured)
    @wp.kernel(module="unique", module_options={"fuse_fp": False, "enable_backward": False})
    def trace_kernel(handle: handle_type, rays: RayBatch, any_hit: int, first: int, stride: int, out: HitArrays,
                     validate: int, bad: wp.array(dtype=int)):
        # blocks of INTERLEAVE_BLOCK rays, block first, first + stride, ...: one launch per host
        # thread, interleaved so every thread gets a fair share of the expensive rays; whole blocks
        # so that two threads never write the same cache lines
        tid = wp.tid()
        i = ((tid // INTERLEAVE_BLOCK) * stride + first) * INTERLEAVE_BLOCK + tid % INTERLEAVE_BLOCK
        if i >= rays.origins.shape[0]:
            return
        o = rays.origins[i]
        t = ray_interval(rays, i)
        if validate != 0:
            record_bad_ray(o, rays.directions[i], t[0], t[1], i, bad)
        # exact power-of-two rescale: identical results for ordinary directions, and directions whose
        # components are all tiny (e.g. (0, 0, 1e-30)) are not mistaken for zero
        s = direction_scale(rays.directions[i])
        d = rays.directions[i] * s
        if any_hit != 0:
            h = any_fn(handle, o, d, t[0] / s, t[1] / s)
        else:
            h = closest_fn(handle, o, d, t[0] / s, t[1] / s)
        store_hit(out, i, h.t * s, h.prim, h.u, h.v, h.cost, h.tests)
        if wp.static(WITH_INSTANCE):
            out.instance[i] = h.instance
        if h.capped != 0:
            wp.atomic_add(bad, 3, 1)

    return trace_kernel


def launch_trace(kernel, handle, dev, o, d, t0, t1, any_hit, out, threads, flags):
    """Runs a make_trace_kernel kernel on rays already on ``dev`` into ``out`` (dict of t, prim, u,
    v, cost and optionally tests and instance arrays; a missing tests array is allocated), split over
    the host threads. No validation or copies (what the benchmark times). Returns the bad-ray record
    (``flags``, or a fresh one), for note_capped."""
    n = o.shape[0]
    if "tests" not in out:
        out["tests"] = wp.empty(n, dtype=int, device=dev)
    validate = 0 if flags is None else 1
    if flags is None:
        flags = new_bad_ray_record(dev)
    rays = ray_batch(o, d, t0, t1, dev)
    hits = hit_arrays(out)
    flag = 1 if any_hit else 0
    block = int(INTERLEAVE_BLOCK)

    def launch(first, stride, count):
        wp.launch(kernel, count * block, [handle, rays, flag, first, stride, hits, validate, flags], device=dev)

    parallel.run_interleaved(launch, (n + block - 1) // block, threads if dev.is_cpu else 1)
    wp.synchronize_device(dev)
    return flags


BASIC_FIELDS = ("t", "prim", "u", "v", "cost", "tests")
EXTRA_FIELDS = ("normal", "point", "geom_id")

# what geometry.ray_flag codes mean, for the error message
RAY_FLAG_MESSAGES = {1: "an origin contains NaN or inf", 2: "a direction contains NaN or inf", 3: "a direction is zero",
                     4: "tmin or tmax is NaN", 5: "tmin > tmax", 6: "tmin < 0"}


class _Rays:
    """A ray batch as flat device arrays, and how to give results back in the caller's kind and shape."""

    def __init__(self, origins, directions, tmin, tmax, device):
        self.device = device
        o, self.kind, self.shape, keep_o = _vec3_array(origins, "origins", device)
        d, _, dshape, keep_d = _vec3_array(directions, "directions", device)
        if dshape != self.shape:
            raise ValueError(f"origins and directions must have the same leading shape, got {self.shape} and {dshape}")
        self.o, self.d = o, d
        self.n = int(np.prod(self.shape, dtype=np.int64))
        self.t0 = _interval(tmin, "tmin", self.shape, self.n, device)
        self.t1 = _interval(tmax, "tmax", self.shape, self.n, device)
        self._keep = (keep_o, keep_d)  # host buffers the device arrays alias

    def wrap(self, arrays):
        """Hits in the caller's kind: numpy in -> numpy out, wp.array in -> wp.array out (on the
        structure's device), a torch tensor in -> torch tensors; leading shape restored."""
        out = {}
        for k, a in arrays.items():
            shape = self.shape + ((3,) if a.dtype == wp.vec3 else ())
            if self.kind == "numpy":
                out[k] = a.numpy().reshape(shape)
            elif self.kind == "torch":
                out[k] = wp.to_torch(a).reshape(shape)
            else:
                out[k] = a.reshape(self.shape) if self.shape != (self.n,) else a
        return Hits(**out)


def _kind_of(x):
    if isinstance(x, wp.array):
        return "warp"
    if type(x).__module__.split(".")[0] == "torch":
        return "torch"
    return "numpy"


def check_vec3_array(a: np.ndarray, name: str) -> np.ndarray:
    """``a`` if it is a floating-point array of shape (..., 3): the one dtype/shape check of every
    batch input (rays, points)."""
    if a.dtype.kind != "f":
        raise TypeError(f"{name} must be floating point, got dtype {a.dtype}")
    if a.ndim < 1 or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {a.shape}")
    return a


def _vec3_array(x, name, device):
    """(array of vec3 on device, input kind, leading shape, host buffer kept alive)."""
    kind = _kind_of(x)
    if kind == "torch":
        if not x.dtype.is_floating_point:
            raise TypeError(f"{name} must be floating point, got {x.dtype}")
        x = wp.from_torch(x.detach().float().contiguous())
    if isinstance(x, wp.array):
        if x.dtype == wp.vec3:
            shape = tuple(x.shape)
            flat = x if x.ndim == 1 and x.is_contiguous else x.contiguous().flatten()
        else:
            if x.dtype not in (wp.float32, wp.float64, wp.float16):
                raise TypeError(f"{name} must be floating point, got {wp.types.type_repr(x.dtype)}")
            if x.ndim < 1 or x.shape[-1] != 3:
                raise ValueError(f"{name} must have shape (..., 3), got {tuple(x.shape)}")
            shape = tuple(x.shape[:-1])
            if x.dtype != wp.float32 or not x.is_contiguous:
                x = wp.array(x.numpy().astype(np.float32), device=x.device)  # documented copy
            count = int(np.prod(shape, dtype=np.int64))
            flat = x.reshape((count, 3)).view(wp.vec3)
        if flat.device != device:
            flat = flat.to(device)  # documented copy across devices
        return flat, kind, shape, None
    a = check_vec3_array(np.asarray(x), name)
    shape = a.shape[:-1]
    host = np.ascontiguousarray(a.reshape(-1, 3), dtype=np.float32)
    if device.is_cpu:
        return wp.array(host, dtype=wp.vec3, device=device, copy=False), kind, shape, host
    return wp.array(host, dtype=wp.vec3, device=device), kind, shape, None


def _interval(x, name, shape, n, device):
    if isinstance(x, wp.array) or _kind_of(x) == "torch":
        a = wp.from_torch(x.detach().float().contiguous()) if _kind_of(x) == "torch" else x
        if tuple(a.shape) != tuple(shape) and not (a.ndim == 1 and a.shape[0] == n and len(shape) == 1):
            raise ValueError(f"{name} must be a scalar or have the rays' leading shape {shape}, got {tuple(a.shape)}")
        if a.dtype != wp.float32:
            a = wp.array(a.numpy().astype(np.float32), device=device)
        a = a.flatten() if a.ndim > 1 else a
        return a if a.device == device else a.to(device)
    a = np.asarray(x)
    if a.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a number or an array of numbers, got dtype {a.dtype}")
    if a.ndim == 0:
        v = float(a)
        if np.isnan(v):
            raise ValueError(f"{name} is NaN")
        return np.float32(v)  # passed to the kernel as a scalar (see ray_batch)
    if a.shape != tuple(shape):
        raise ValueError(f"{name} must be a scalar or have the rays' leading shape {tuple(shape)}, got {a.shape}")
    return wp.array(np.ascontiguousarray(a.reshape(-1), dtype=np.float32), dtype=float, device=device)


_EMPTY_INTERVALS = {}


def ray_batch(o, d, t0, t1, device):
    """The kernels' RayBatch of device arrays o, d and interval ends t0, t1 (each a per-ray float
    array or a scalar)."""
    from .kernels.geometry import RayBatch

    rays = RayBatch()
    rays.origins = o
    rays.directions = d
    rays.tmins, rays.tmin_s = _interval_arg(t0, device)
    rays.tmaxs, rays.tmax_s = _interval_arg(t1, device)
    return rays


def _interval_arg(t, device):
    """(array, scalar) for a ray interval end given as a per-ray array or a scalar (then the array is
    empty)."""
    if isinstance(t, wp.array):
        return t, 0.0
    key = str(device)
    if key not in _EMPTY_INTERVALS:
        _EMPTY_INTERVALS[key] = wp.empty(0, dtype=float, device=device)
    return _EMPTY_INTERVALS[key], float(t)


def hit_arrays(out):
    """The kernels' HitArrays of the result dict ``out`` (t, prim, u, v, cost, tests and optionally
    instance arrays; without instance, prim stands in: only the instanced trace kernel writes it)."""
    from .kernels.geometry import HitArrays

    hits = HitArrays()
    for name in ("t", "prim", "u", "v", "cost", "tests"):
        setattr(hits, name, out[name])
    hits.instance = out.get("instance", out["prim"])
    return hits


def tree_stats(leaf_counts: np.ndarray, n_triangles: int, nodes: int, depth: int, max_depth: int) -> dict:
    """The tree statistics of the kd-tree, octree and BIH, one definition; leaf_counts: triangles per
    leaf. references: their sum; max/avg over the non-empty leaves."""
    full = leaf_counts[leaf_counts > 0]
    refs = int(leaf_counts.sum())
    return dict(nodes=int(nodes), depth=int(depth), max_depth=int(max_depth), leaves=int(leaf_counts.size),
                empty_leaves=int(leaf_counts.size - full.size), references=refs,
                refs_per_triangle=refs / max(n_triangles, 1), max_leaf_refs=int(full.max()) if full.size else 0,
                avg_leaf_refs=float(full.mean()) if full.size else 0.0)


def concat_into(dst: wp.array, parts, scale: int = 1):
    """Copies parts, a list of (array, count), back to back into dst (a tree's per-level arrays into
    its final one); scale: dst elements per counted item (e.g. 2 words per node)."""
    off = 0
    for a, c in parts:
        if c:
            wp.copy(dst, a, dest_offset=scale * off, count=scale * c)
        off += c


def new_bad_ray_record(device):
    """The 4-int record of a trace kernel: invalid rays, the first one's index (starts at int32 max),
    its code; rays whose traversal reached a step cap (geometry.record_bad_ray)."""
    return wp.array([0, 2**31 - 1, 0, 0], dtype=int, device=device)


def note_capped(accel, record) -> int:
    """Rays of the last trace whose traversal reached a step cap: counted in stats, warned about
    (a cap is a safety bound that correct traversals never reach; their result may be incomplete)."""
    capped = int(record.numpy()[3])
    if capped:
        import warnings

        accel.stats["capped_rays"] = accel.stats.get("capped_rays", 0) + capped
        warnings.warn(f"{accel.kind}: {capped} rays reached a traversal step cap; their results may be incomplete",
                      RuntimeWarning, stacklevel=3)
    return capped


def raise_for_bad_rays(bad, rays):
    """After a validated trace: ValueError naming the first invalid ray and what is wrong with it."""
    count, first = (int(x) for x in bad.numpy()[:2])
    if count == 0:
        return
    from .kernels.geometry import bad_ray_code

    wp.launch(bad_ray_code, 1, [ray_batch(rays.o, rays.d, rays.t0, rays.t1, bad.device), bad], device=bad.device)
    code = int(bad.numpy()[2])
    where = tuple(int(i) for i in np.unravel_index(first, rays.shape)) if len(rays.shape) > 1 else first
    raise ValueError(f"{count} invalid rays; first: ray {where}: {RAY_FLAG_MESSAGES[code]}")

def _array_bytes(a: wp.array) -> int:
    return int(a.size) * wp.types.type_size_in_bytes(a.dtype)


class _LiveBytes:
    """The bytes a build holds in tracked arrays, and their peak (no reference to the structure, so
    the arrays' finalizers do not keep it alive); ``inputs``: ids of the arrays counted by
    Accel.hold_inputs."""

    def __init__(self):
        self.now = 0
        self.peak = 0
        self.inputs = set()

    def take(self, nbytes: int):
        self.now += nbytes
        self.peak = max(self.peak, self.now)

    def release(self, nbytes: int):
        self.now -= nbytes


class Accel:
    """Base of every structure. Subclasses implement ``_build()`` which sets ``self.handle`` (a
    ``wp.struct``), fills ``self.arrays`` (name -> wp.array owned by the structure, for exact memory
    accounting) and may add kind-specific entries to ``self.stats``. Class attributes ``handle_type``,
    ``closest_fn`` and ``any_fn`` name the in-kernel queries."""

    kind = "abstract"
    handle_type = None
    closest_fn = None
    any_fn = None
    # the same queries without their own direction rescale, for the trace kernel (which rescaled already)
    trace_closest_fn = None
    trace_any_fn = None
    _kernel_cache: dict = {}

    def __init__(self, scene: Scene, device=None, triangle_test: str = "watertight", **params):
        if triangle_test not in ("watertight", "fast"):
            raise ValueError(f"triangle_test must be 'watertight' or 'fast', got {triangle_test!r}")
        self.scene = scene
        self.device = wp.get_device(device)
        self.triangle_test = triangle_test
        self.params = dict(params)
        self.arrays: dict[str, wp.array] = {}
        self.stats: dict = {"kind": self.kind, "triangles": scene.num_triangles, "device": str(self.device)}
        self.handle = None
        self._check_params()
        self._load_modules()
        wp.synchronize_device(self.device)
        self.stats["pass_seconds"] = {}
        self._live = _LiveBytes()
        t0 = time.perf_counter()
        self._build()
        wp.synchronize_device(self.device)
        self.stats["build_seconds"] = time.perf_counter() - t0
        if self._live.peak:  # the kinds that allocate through alloc()
            self.stats["peak_live_bytes"] = self._live.peak
        self.stats["memory_bytes"] = self.memory_bytes()

    # ---- the build runtime every kind uses (one pass timer, one budgeted allocator)
    @contextmanager
    def timed_pass(self, name: str):
        """Times one build pass into ``stats["pass_seconds"][name]`` (summed when a pass repeats, e.g.
        per level); synchronizes the device so asynchronous (CUDA) launches are counted where they run."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            wp.synchronize_device(self.device)
            passes = self.stats["pass_seconds"]
            passes[name] = passes.get(name, 0.0) + time.perf_counter() - t0

    def budget_check(self, what: str, nbytes: int, live: bool = False):
        """Raises BudgetError before allocating ``nbytes`` for ``what`` when it (plus the bytes the build
        holds now, with ``live=True``) passes ``max_memory_bytes``; names the parameters to lower."""
        from .params import check_budget

        total = int(nbytes) + (self._live_bytes if live else 0)
        if live:
            what = f"{what} ({int(nbytes) / 2**20:.1f} MiB on top of {self._live_bytes / 2**20:.1f} MiB live)"
        check_budget(self.kind, total, self.param("max_memory_bytes"), what, lower=self.budget_hint())

    def budget_hint(self) -> str:
        """The parameters a user lowers to fit the budget (named in BudgetError messages)."""
        return ""

    def alloc(self, n, dtype=int, what: str = "", fill=None) -> wp.array:
        """``wp.empty`` (``wp.full`` with ``fill``) after checking the live total (the arrays this build
        allocated here and still holds, plus ``hold``'s) against the budget. An array counts as live
        until it is garbage collected (its views keep it), so the check covers the build's real peak."""
        n = max(int(n), 1)
        nbytes = n * wp.types.type_size_in_bytes(dtype)
        self.budget_check(what, nbytes, live=True)
        if fill is None:
            a = wp.empty(n, dtype=dtype, device=self.device)
        else:
            a = wp.full(n, fill, dtype=dtype, device=self.device)
        return self.hold(a)

    def hold(self, *arrays):
        """Counts arrays the build made without ``alloc`` as live until they are collected; each array
        once. Returns the first."""
        for a in arrays:
            if getattr(a, "_budget_release", None) is None:
                a._budget_release = (self._live, weakref.finalize(a, self._live.release, _array_bytes(a)))
                self._live.take(_array_bytes(a))
        return arrays[0] if arrays else None

    def hold_inputs(self, *arrays):
        """Counts arrays the build reads but may not own (the scene's cached vertices, which outlive it)
        as live for the whole build, each once, without a finalizer: repeated builds on one scene do
        not pile finalizers on its arrays. Returns the first."""
        for a in arrays:
            if id(a) not in self._live.inputs:
                self._live.inputs.add(id(a))
                self._live.take(_array_bytes(a))
        return arrays[0] if arrays else None

    def free(self, *arrays):
        """Stops counting arrays now (for a caller that drops them itself)."""
        for a in arrays:
            mark = getattr(a, "_budget_release", None)
            if mark is not None and mark[0] is self._live:
                mark[1]()

    @property
    def _live_bytes(self) -> int:
        return self._live.now

    # ---- hooks for subclasses
    def _check_params(self):
        """Raise ValueError/TypeError for bad parameters before anything runs: unknown names, then each
        declared parameter against its schema (subclasses add cross-parameter checks)."""
        unknown = set(self.params) - set(self.defaults())
        if unknown:
            raise TypeError(f"{self.kind}: unknown parameters {sorted(unknown)}; known: {sorted(self.defaults())}")
        for name, p in self.schema().items():
            p.check(self.kind, name, self.param(name))

    @classmethod
    def schema(cls) -> dict:
        """name -> params.Param: every build parameter, declared once (type, range, default, doc)."""
        return {}

    @classmethod
    def defaults(cls) -> dict:
        return {k: p.default for k, p in cls.schema().items()}

    @classmethod
    def variants(cls) -> list:
        """Parameter sets the hard-case suite runs for this kind (named), the default first. Every
        traversal/builder/option that changes which code runs must appear here."""
        return [("default", {})]

    def planes(self) -> list:
        """The structure's real planes per axis [x, y, z] (float32 arrays, as the traversal uses them:
        grid cell planes after padding, kd split planes as stored, BVH node box faces). The hard-case
        suite puts origins exactly on them and rays exactly within them."""
        return [np.empty(0, np.float32)] * 3

    def param(self, name):
        return self.params.get(name, self.defaults()[name])

    def _modules(self):
        """Warp modules whose kernels this structure launches (loaded before timing/threads)."""
        return []

    def _build(self):
        raise NotImplementedError

    # ---- dynamic scenes
    def update(self, vertices, mode: str = "auto") -> str:
        """New vertex positions, same triangles: ``vertices`` of the scene's shape (numpy or wp.array), or
        a Scene with the same faces (e.g. ``scene.with_vertices(v)``, its device copies made already).
        Structures that can refit (the BVH) refit in "auto" mode, and rebuild when the refit lost too
        much quality; all others rebuild. Returns what happened ("refit", "rebuild", "refit+rebuild"),
        also in ``stats["update"]``, with ``stats["update_seconds"]``."""
        if mode not in ("auto", "rebuild", "refit"):
            raise ValueError(f"mode must be 'auto', 'refit' or 'rebuild', got {mode!r}")
        if mode == "refit" and not self.can_refit():
            raise ValueError(f"{self.kind} cannot refit (its cells/splits depend on the positions); "
                             f"use mode='auto' or 'rebuild'")
        if isinstance(vertices, Scene):
            scene = vertices
            same = scene.faces is self.scene.faces or (scene.faces.shape == self.scene.faces.shape and
                                                        np.array_equal(scene.faces, self.scene.faces))
            if not same or scene.vertices.shape != self.scene.vertices.shape:
                raise ValueError("update: the new scene must have the same faces and vertex count (topology "
                                 "kept); build a new structure for new topology")
        else:
            scene = self.scene.with_vertices(vertices)
        t0 = time.perf_counter()
        done = self._update(scene, mode)
        wp.synchronize_device(self.device)
        self.stats["update_seconds"] = time.perf_counter() - t0
        self.stats["update"] = done
        return done

    @classmethod
    def can_refit(cls) -> bool:
        return False

    def _update(self, scene, mode):
        self._rebuild(scene)
        return "rebuild"

    def _rebuild(self, scene):
        """A fresh build on ``scene`` in this object (same parameters and device)."""
        keep = {k: self.stats[k] for k in ("update", "update_seconds", "updates") if k in self.stats}
        self.__init__(scene, device=self.device, triangle_test=self.triangle_test, **self.params)
        self.stats.update(keep)

    # ---- shared machinery
    def _load_modules(self):
        for m in self._modules():
            wp.load_module(m, device=self.device)
        wp.load_module(self._trace_kernel().module, device=self.device)

    def triangles(self, verts=None):
        """The Triangles struct in the layout chosen by ``triangle_test`` (memory counted once), of the
        scene's triangles or of ``verts`` (3 vec3 per triangle, e.g. reordered by the structure)."""
        from .kernels.geometry import Triangles
        from .kernels.brute_force import precompute_fast

        tris = Triangles()
        src = self.scene.tri_verts_array(self.device) if verts is None else verts
        if self.triangle_test == "fast":
            data = wp.empty_like(src)
            wp.launch(precompute_fast, self.scene.num_triangles, [src, data], device=self.device)
            tris.data = data
            tris.fast = 1
        else:
            tris.data = src
            tris.fast = 0
        self.arrays["triangles"] = tris.data
        return tris

    def memory_bytes(self) -> int:
        seen = set()
        total = 0
        for a in self.arrays.values():
            if a is None or id(a) in seen:
                continue
            seen.add(id(a))
            total += a.capacity if hasattr(a, "capacity") and a.capacity else a.size * wp.types.type_size_in_bytes(a.dtype)
        return int(total) + self.extra_memory_bytes()

    def extra_memory_bytes(self) -> int:
        return 0

    def trace_funcs(self):
        """(closest, any): the in-kernel queries ``trace`` runs for this built structure, its chosen
        variants (traversal, ...) compiled in; they get directions the trace kernel has rescaled."""
        return self.trace_closest_fn or self.closest_fn, self.trace_any_fn or self.any_fn

    def query_funcs(self):
        """(closest_hit, any_hit): this built structure's specialized @wp.funcs for a user kernel, any
        direction length: ``closest_hit(accel.handle, o, d, tmin, tmax) -> Hit``. The class-level
        ``closest_fn`` / ``any_fn`` are the kind's defaults; these follow the build's parameters."""
        return self.closest_fn, self.any_fn

    def _trace_kernel(self):
        closest, anyf = self.trace_funcs()
        key = (self.handle_type, closest, anyf)
        if key not in Accel._kernel_cache:
            Accel._kernel_cache[key] = make_trace_kernel(self.handle_type, closest, anyf)
        return Accel._kernel_cache[key]

    def trace(self, origins, directions, tmin=0.0, tmax=np.inf, any_hit=False, threads=None, validate=True,
              out=None, fields=None, face_forward=False) -> Hits:
        """Traces a batch of rays (..., 3): numpy (any float dtype, converted to float32), wp.array
        (vec3 or float (..., 3); on the structure's device no copy is made, on another device it is
        copied there) or torch tensors; results come back in the same kind and leading shape.
        ``threads``: CPU host threads (default all cores; 1 = one launch). ``validate`` checks every
        ray inside the trace kernel and raises ValueError naming the first bad one. ``out``: Hits
        of wp.arrays from an earlier call with the same number of rays, reused. ``fields``: extra
        fields to compute, any of "normal" (unit geometric normal in winding order; facing against
        the ray with ``face_forward=True``), "point" (hit point on the triangle), "geom_id" (mesh id,
        ``scene.mesh_ids``); computed only when asked."""
        extra = tuple(fields or ())
        unknown = [f for f in extra if f not in EXTRA_FIELDS + BASIC_FIELDS]
        if unknown:
            raise ValueError(f"unknown fields {unknown}; known: {list(BASIC_FIELDS + EXTRA_FIELDS)}")
        extra = tuple(f for f in EXTRA_FIELDS if f in extra)
        rays = _Rays(origins, directions, tmin, tmax, self.device)
        n, dev = rays.n, self.device
        if out is not None:
            arrays = {k: getattr(out, k) for k in ("t", "prim", "u", "v", "cost", "tests")}
            for k, a in arrays.items():
                if not isinstance(a, wp.array) or a.size != n or a.device != dev:
                    raise ValueError(f"out.{k} must be a wp.array of {n} elements on {dev}")
            arrays = {k: (a.flatten() if a.ndim > 1 else a) for k, a in arrays.items()}
        else:
            arrays = dict(
                t=wp.empty(n, dtype=float, device=dev),
                prim=wp.empty(n, dtype=int, device=dev),
                u=wp.empty(n, dtype=float, device=dev),
                v=wp.empty(n, dtype=float, device=dev),
                cost=wp.empty(n, dtype=int, device=dev),
                tests=wp.empty(n, dtype=int, device=dev),
            )
        bad = new_bad_ray_record(dev) if validate else None
        capped = self.trace_device(rays.o, rays.d, rays.t0, rays.t1, any_hit, arrays, threads, flags=bad)
        if validate and n:
            raise_for_bad_rays(bad, rays)
        if extra:
            from .kernels import rays as RK

            rec = dict(normal=wp.empty(n, dtype=wp.vec3, device=dev), point=wp.empty(n, dtype=wp.vec3, device=dev),
                       geom_id=wp.empty(n, dtype=int, device=dev))
            ids = self.scene.mesh_ids_array(dev)
            wp.launch(RK.hit_record_kernel, n, [self.scene.tri_verts_array(dev), ids, arrays["prim"], arrays["u"],
                                                 arrays["v"], rays.d, 1 if face_forward else 0, rec["normal"],
                                                 rec["point"], rec["geom_id"]], device=dev)
            arrays = dict(arrays, **{k: rec[k] for k in extra})
        if out is not None:
            for k in extra:
                setattr(out, k, arrays[k])
            out.capped = capped
            return out
        hits = rays.wrap(arrays)
        hits.capped = capped
        return hits

    def trace_device(self, o, d, t0, t1, any_hit, out, threads=None, flags=None):
        """Traces rays already on the device into ``out`` (dict of t, prim, u, v, cost and optionally
        tests arrays; a missing tests array is allocated); ``t0``/``t1``: per-ray float arrays or
        scalars. No validation or copies: this is what the benchmark times."""
        flags = launch_trace(self._trace_kernel(), self.handle, self.device, o, d, t0, t1, any_hit, out, threads, flags)
        return note_capped(self, flags)

    def __repr__(self):
        return f"<{self.kind} on {self.scene!r}, {self.stats.get('memory_bytes', 0) / 2**20:.2f} MiB>"


# ---------------------------------------------------------------- pickling and save / load
# A built structure is its Python attributes plus device arrays and wp.structs (its handle). They are
# encoded generically: wp.arrays become numpy arrays (the same array referenced twice stays one array),
# structs become (module, name, fields). Loading rebuilds them on the chosen device: bit-identical hits.


def _struct_ref(struct_obj):
    cls = struct_obj.cls
    return cls.__module__, cls.__qualname__


def _resolve_struct(ref):
    import importlib

    module, name = ref
    obj = importlib.import_module(module)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def _is_struct_instance(x):
    return hasattr(x, "_cls") and hasattr(getattr(x, "_cls"), "vars") and hasattr(x, "numpy_value")


def _encode(x, memo, blobs):
    if isinstance(x, wp.array):
        key = id(x)
        if key not in memo:
            dtype = x.dtype
            dt = ("struct", _struct_ref(dtype)) if isinstance(dtype, wp._src.codegen.Struct) else ("type", dtype)
            memo[key] = len(blobs)
            blobs.append((x.numpy(), dt))
        return ("__wparray__", memo[key])
    if _is_struct_instance(x):
        fields = {name: _encode(getattr(x, name), memo, blobs) for name in x._cls.vars}
        return ("__wpstruct__", _struct_ref(x._cls), fields)
    if isinstance(x, dict):
        return ("__dict__", {k: _encode(v, memo, blobs) for k, v in x.items()})
    if isinstance(x, (list, tuple)):
        return ("__seq__", type(x) is tuple, [_encode(v, memo, blobs) for v in x])
    if isinstance(x, wp._src.context.Device):
        return ("__device__", str(x))
    return ("__plain__", x)


def _decode(x, blobs, device, cache):
    tag = x[0]
    if tag == "__wparray__":
        i = x[1]
        if i not in cache:
            data, (kind, dt) = blobs[i]
            dtype = _resolve_struct(dt) if kind == "struct" else dt
            cache[i] = wp.array(data, dtype=dtype, device=device)
        return cache[i]
    if tag == "__wpstruct__":
        s = _resolve_struct(x[1])()
        for name, v in x[2].items():
            setattr(s, name, _decode(v, blobs, device, cache))
        return s
    if tag == "__dict__":
        return {k: _decode(v, blobs, device, cache) for k, v in x[1].items()}
    if tag == "__seq__":
        seq = [_decode(v, blobs, device, cache) for v in x[2]]
        return tuple(seq) if x[1] else seq
    if tag == "__device__":
        return device
    return x[1]


def _accel_getstate(self):
    if getattr(self, "rebuild_on_load", False):
        return {"rebuild": True, "kind": self.kind, "scene": self.scene, "triangle_test": self.triangle_test,
                "params": dict(self.params), "device": str(self.device)}
    blobs = []
    attrs = {k: v for k, v in self.__dict__.items() if k not in ("scene",)}
    enc = _encode(attrs, {}, blobs)
    return {"rebuild": False, "scene": self.scene, "attrs": enc, "blobs": blobs, "device": str(self.device)}


def _accel_setstate(self, state, device=None):
    device = wp.get_device(device if device is not None else state["device"])
    if state["rebuild"]:
        fresh = type(self)(state["scene"], device=device, triangle_test=state["triangle_test"], **state["params"])
        self.__dict__.update(fresh.__dict__)
        return
    self.__dict__.update(_decode(state["attrs"], state["blobs"], device, {}))
    self.scene = state["scene"]
    self.device = device
    self.stats["device"] = str(device)
    self._load_modules()


Accel.__getstate__ = _accel_getstate
Accel.__setstate__ = _accel_setstate


def _save(self, path):
    """Writes the built structure to ``path`` (a pickle of numpy arrays and plain values; load with
    ``warp_accel.load``). Only load files you trust: this is pickle."""
    import pickle

    with open(path, "wb") as f:
        pickle.dump(self, f, protocol=pickle.HIGHEST_PROTOCOL)


Accel.save = _save


def load(path, device=None) -> "Accel":
    """Reads a structure written by ``accel.save(path)`` onto ``device`` (default: the device it was
    saved from). Only load files you trust: this is pickle."""
    import pickle

    with open(path, "rb") as f:
        state_obj = pickle.load(f)
    if device is None:
        return state_obj
    state = state_obj.__getstate__()
    out = object.__new__(type(state_obj))
    _accel_setstate(out, state, device)
    return out
