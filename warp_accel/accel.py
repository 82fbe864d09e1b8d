"""The Accel base class (build, trace, stats, handle) and the registry of structure kinds."""


import time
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

    @property
    def visits(self) -> np.ndarray:
        """Node or cell visits per ray."""
        return self.cost - (0 if self.tests is None else self.tests)

    def __len__(self):
        return len(self.t)

    @property
    def hit(self) -> np.ndarray:
        """True where the ray hit (a warp_mesh any-hit reports prim = -2: hit, face unknown)."""
        return self.prim != -1


INTERLEAVE_BLOCK = wp.constant(64)


def make_trace_kernel(handle_type, closest_fn, any_fn):
    """One batch kernel per structure: ray i of the (sub)range calls the structure's query."""
    from .kernels.geometry import Hit, direction_scale  # noqa: F401  (kernel closure needs the type importable)

    # fuse_fp off: FMA contraction would round the two edge functions of a shared edge differently,
    # which breaks the watertight test (no speed difference measured on CPU).
    @wp.kernel(module="unique", module_options={"fuse_fp": False})
    def trace_kernel(
        handle: handle_type,
        origins: wp.array(dtype=wp.vec3),
        directions: wp.array(dtype=wp.vec3),
        tmins: wp.array(dtype=float),
        tmaxs: wp.array(dtype=float),
        any_hit: int,
        first: int,
        stride: int,
        out_t: wp.array(dtype=float),
        out_prim: wp.array(dtype=int),
        out_u: wp.array(dtype=float),
        out_v: wp.array(dtype=float),
        out_cost: wp.array(dtype=int),
        out_tests: wp.array(dtype=int),
    ):
        # blocks of INTERLEAVE_BLOCK rays, block first, first + stride, ...: one launch per host
        # thread, interleaved so every thread gets a fair share of the expensive rays; whole blocks
        # so that two threads never write the same cache lines
        tid = wp.tid()
        i = ((tid // INTERLEAVE_BLOCK) * stride + first) * INTERLEAVE_BLOCK + tid % INTERLEAVE_BLOCK
        if i >= origins.shape[0]:
            return
        # exact power-of-two rescale: identical results for ordinary directions, and directions whose
        # components are all tiny (e.g. (0, 0, 1e-30)) are not mistaken for zero
        s = direction_scale(directions[i])
        d = directions[i] * s
        if any_hit != 0:
            h = any_fn(handle, origins[i], d, tmins[i] / s, tmaxs[i] / s)
        else:
            h = closest_fn(handle, origins[i], d, tmins[i] / s, tmaxs[i] / s)
        out_t[i] = h.t * s
        out_prim[i] = h.prim
        out_u[i] = h.u
        out_v[i] = h.v
        out_cost[i] = h.cost + h.tests
        out_tests[i] = h.tests

    return trace_kernel


def _ray_array(x, name, n=None):
    if isinstance(x, wp.array):
        x = x.numpy()
    x = np.asarray(x)
    if x.dtype.kind != "f":
        raise TypeError(f"{name} must be floating point, got dtype {x.dtype}")
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {x.shape}")
    if n is not None and x.shape[0] != n:
        raise ValueError(f"{name} has {x.shape[0]} rows, origins have {n}")
    return np.ascontiguousarray(x, dtype=np.float32)


def _interval_array(x, name, n):
    x = np.asarray(x.numpy() if isinstance(x, wp.array) else x)
    if x.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a number or an array of numbers, got dtype {x.dtype}")
    if x.ndim == 0:
        x = np.full(n, float(x), dtype=np.float32)
    elif x.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {x.shape}")
    x = x.astype(np.float32)
    if np.isnan(x).any():
        raise ValueError(f"{name} contains NaN")
    return x


def prepare_rays(origins, directions, tmin, tmax, validate=True):
    """Checks and converts a ray batch; returns float32 numpy (o, d, tmin, tmax)."""
    o = _ray_array(origins, "origins")
    d = _ray_array(directions, "directions", o.shape[0])
    n = o.shape[0]
    t0 = _interval_array(tmin, "tmin", n)
    t1 = _interval_array(tmax, "tmax", n)
    if validate:
        if not np.all(np.isfinite(o)):
            raise ValueError("origins contain NaN or inf")
        if not np.all(np.isfinite(d)):
            raise ValueError("directions contain NaN or inf")
        zero = ~np.any(d != 0.0, axis=1)
        if zero.any():
            raise ValueError(f"{int(zero.sum())} directions are zero (first: ray {int(np.argmax(zero))})")
        if np.any(t0 > t1):
            raise ValueError(f"tmin > tmax for {int((t0 > t1).sum())} rays (first: ray {int(np.argmax(t0 > t1))})")
        if np.any(t0 < 0.0):
            raise ValueError("tmin must be >= 0")
    return o, d, t0, t1


class Accel:
    """Base of every structure. Subclasses implement ``_build()`` which sets ``self.handle`` (a
    ``wp.struct``), fills ``self.arrays`` (name -> wp.array owned by the structure, for exact memory
    accounting) and may add kind-specific entries to ``self.stats``. Class attributes ``handle_type``,
    ``closest_fn`` and ``any_fn`` name the in-kernel queries."""

    kind = "abstract"
    handle_type = None
    closest_fn = None
    any_fn = None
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
        t0 = time.perf_counter()
        self._build()
        wp.synchronize_device(self.device)
        self.stats["build_seconds"] = time.perf_counter() - t0
        self.stats["memory_bytes"] = self.memory_bytes()

    # ---- hooks for subclasses
    def _check_params(self):
        """Raise ValueError/TypeError for bad parameters before anything runs."""
        unknown = set(self.params) - set(self.defaults())
        if unknown:
            raise TypeError(f"{self.kind}: unknown parameters {sorted(unknown)}; known: {sorted(self.defaults())}")

    @classmethod
    def defaults(cls) -> dict:
        return {}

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

    # ---- shared machinery
    def _load_modules(self):
        for m in self._modules():
            wp.load_module(m, device=self.device)
        wp.load_module(self._trace_kernel().module, device=self.device)

    def triangles(self):
        """The Triangles struct in the layout chosen by ``triangle_test`` (memory counted once)."""
        from .kernels.geometry import Triangles
        from .kernels.brute_force import precompute_fast

        tris = Triangles()
        src = self.scene.tri_verts_array(self.device)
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

    @classmethod
    def _trace_kernel(cls):
        key = cls
        if key not in Accel._kernel_cache:
            Accel._kernel_cache[key] = make_trace_kernel(cls.handle_type, cls.closest_fn, cls.any_fn)
        return Accel._kernel_cache[key]

    def trace(self, origins, directions, tmin=0.0, tmax=np.inf, any_hit=False, threads=None, validate=True) -> Hits:
        """Traces a batch. ``threads``: CPU host threads (default all cores; 1 = one launch)."""
        o, d, t0, t1 = prepare_rays(origins, directions, tmin, tmax, validate)
        n = o.shape[0]
        dev = self.device
        buf = dict(
            o=wp.array(o, dtype=wp.vec3, device=dev),
            d=wp.array(d, dtype=wp.vec3, device=dev),
            t0=wp.array(t0, dtype=float, device=dev),
            t1=wp.array(t1, dtype=float, device=dev),
        )
        out = dict(
            t=wp.empty(n, dtype=float, device=dev),
            prim=wp.empty(n, dtype=int, device=dev),
            u=wp.empty(n, dtype=float, device=dev),
            v=wp.empty(n, dtype=float, device=dev),
            cost=wp.empty(n, dtype=int, device=dev),
            tests=wp.empty(n, dtype=int, device=dev),
        )
        self.trace_device(buf["o"], buf["d"], buf["t0"], buf["t1"], any_hit, out, threads)
        return Hits(**{k: a.numpy() for k, a in out.items()})

    def trace_device(self, o, d, t0, t1, any_hit, out, threads=None):
        """Traces rays already on the device into ``out`` (dict of t, prim, u, v, cost and optionally
        tests arrays; a missing tests array is allocated). No validation or copies: this is what the
        benchmark times."""
        kernel = self._trace_kernel()
        handle = self.handle
        dev = self.device
        flag = 1 if any_hit else 0

        n = o.shape[0]
        if "tests" not in out:
            out["tests"] = wp.empty(n, dtype=int, device=dev)
        block = int(INTERLEAVE_BLOCK)
        n_blocks = (n + block - 1) // block

        def launch(first, stride, count):
            wp.launch(
                kernel,
                count * block,
                [handle, o, d, t0, t1, flag, first, stride, out["t"], out["prim"], out["u"], out["v"], out["cost"],
                 out["tests"]],
                device=dev,
            )

        parallel.run_interleaved(launch, n_blocks, threads if dev.is_cpu else 1)
        wp.synchronize_device(dev)

    def __repr__(self):
        return f"<{self.kind} on {self.scene!r}, {self.stats.get('memory_bytes', 0) / 2**20:.2f} MiB>"
