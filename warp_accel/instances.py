"""Instances (two-level scenes): many placements of built structures under affine transforms.

    inst = wa.build_instances([(bunny_bvh, T0), (bunny_bvh, T1), (teapot_bvh, T2)])
    hits = inst.trace(origins, directions)      # as Accel.trace, plus hits.instance
    inst.update_transforms(new_transforms)      # top level refit or rebuilt; bottoms untouched

Design (kernels in kernels/instances.py):
- Top level: a binary radix tree (Karras 2012) over the Morton codes of the instances' world boxes
  (the 8 corners of each bottom structure's scene box through the float64 transform, rounded outward
  to float32), sorted with ``wp.utils.radix_sort_pairs``; child boxes refitted level by level. All
  passes are kernels; the host reads back the tree depth and the boxes (for the finiteness check).
- Query: ordered traversal of the top tree with a 64-entry stack; at each candidate instance the ray
  goes into object space with the float32 inverse (direction not renormalised: t is the same
  parameter), and the bottom kind's own closest-/any-hit @wp.func runs on [tmin, best t).
- All instances share one bottom kind and query variant (the kernels are specialised by closure for
  its handle type and query functions); any number of different bottom structures of that kind are
  allowed, their handles stored in a wp.array of the handle struct.

Conservative top-level culling: the world ray's box slack covers the float32 error of the object-space
ray and the bottom structure's own slack (``_slack`` below derives it from the transforms), so the
top level never drops an instance whose bottom query would hit: a closed mesh stays watertight under
any accepted transform (the inside/outside decisions are the bottom's, made on one object-space ray).

Limits: no nesting (an instance is an Accel, not an Instances); transforms with condition number
above MAX_CONDITION are refused; ``fields=`` (normals, points) is not offered by Instances.trace."""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass

import numpy as np
import warp as wp

from .accel import (Accel, Hits, _Rays, launch_trace, make_trace_kernel, new_bad_ray_record, note_capped,
                    raise_for_bad_rays)
from .kernels import instances as K
from .scene import Scene

# the float32 inverse of a transform with condition number k carries ~k * 2^-24 relative error
MAX_CONDITION = 1.0e6
_U = 2.0**-24  # float32 unit roundoff
_EB = 2.0**-20  # geometry.BOX_SLACK_REL: the slab origins move by (|o| + S) * _EB (with_box_slack)
MAX_TOP_DEPTH = 63  # the traversal stack has 64 entries, one push per level


@dataclass
class InstanceHits(Hits):
    """Hits plus ``instance`` (index into the build list, -1 on a miss); ``prim`` is the triangle
    index within that instance's scene."""

    instance: np.ndarray = None


def _bottom_queries(accel):
    """(handle type, closest fn, any fn) exactly as the structure's own trace kernel calls them (a kind
    may pick its traversal per build, e.g. bvh)."""
    closest, anyf = accel.trace_funcs()
    if accel.handle_type is None or closest is None or anyf is None:
        raise ValueError(f"{accel.kind}: the structure declares no in-kernel queries")
    return accel.handle_type, closest, anyf


def _as_affine(t, i):
    """One transform as a (4, 4) float64 array, checked for shape, NaN/inf and the affine last row."""
    what = f"instance {i}"
    try:
        a = np.array(t, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{what}: transform must be a 4x4 (or 3x4) array of numbers ({e})") from None
    if a.shape == (3, 4):
        a = np.vstack([a, [0.0, 0.0, 0.0, 1.0]])
    if a.shape != (4, 4):
        raise ValueError(f"{what}: transform must have shape (4, 4) or (3, 4), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: transform contains NaN or inf")
    if np.any(a[3] != (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f"{what}: transform is not affine: its last row must be (0, 0, 0, 1), got {a[3].tolist()}")
    return a


def _check_transforms(transforms):
    """(lin (n,3,3), trans (n,3), inv (n,3,3), off (n,3)) in float64, or ValueError naming the first
    bad instance: not 4x4/3x4, NaN/inf, not affine, singular or nearly so, overflowing float32."""
    try:
        arrs = [np.asarray(t, dtype=np.float64) for t in transforms]
    except (TypeError, ValueError):
        arrs = None
    if arrs is not None and all(x.shape == (4, 4) for x in arrs):  # the common case, checked at once
        a = np.stack(arrs)
        ok = np.isfinite(a).all(axis=(1, 2)) & np.all(a[:, 3] == (0.0, 0.0, 0.0, 1.0), axis=1)
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            _as_affine(a[i], i)  # raises the precise error
    else:
        a = np.stack([_as_affine(t, i) for i, t in enumerate(transforms)])
    lin = a[:, :3, :3]
    sv = np.linalg.svd(lin, compute_uv=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = sv[:, 0] / sv[:, -1]
    bad = np.flatnonzero(~(sv[:, -1] > 0.0))
    if len(bad):
        raise ValueError(f"instance {int(bad[0])}: transform is singular (its 3x3 part has rank < 3)")
    bad = np.flatnonzero(cond > MAX_CONDITION)
    if len(bad):
        i = int(bad[0])
        raise ValueError(f"instance {i}: transform is nearly singular (condition number {cond[i]:.3g} > "
                         f"{MAX_CONDITION:g}); its float32 inverse would be meaningless")
    inv = np.linalg.inv(lin)
    off = -np.einsum("nij,nj->ni", inv, a[:, :3, 3])
    f32 = np.finfo(np.float32).max
    big = ((np.abs(inv).max(axis=(1, 2)) > f32) | (np.abs(off).max(axis=1) > f32)
           | (np.abs(a[:, :3]).max(axis=(1, 2)) > f32))
    if np.any(big):
        raise ValueError(f"instance {int(np.flatnonzero(big)[0])}: transform or its inverse overflows float32")
    return lin.copy(), a[:, :3, 3].copy(), inv, off


_scene_boxes = weakref.WeakKeyDictionary()


def _scene_box(scene):
    """The scene's box (of the vertices its faces use), computed once per Scene."""
    if scene not in _scene_boxes:
        _scene_boxes[scene] = tuple(np.asarray(b, np.float32) for b in scene.bounds)
    return _scene_boxes[scene]


def _slack(lin, inv, off, bottom_abs, world_abs):
    """(slack_o, slack_abs) of the world ray so that its top-level box tests are conservative for
    every instance's object-space ray. Per instance, with A = lin, M = inv (float32 entries rounded,
    u = 2^-24), c = off, B = max |bottom box coordinate|, W = max |world box coordinate|, infinity
    norms and kappa = || |A| |M| ||:
      - the bottom finds hits up to its own slack _EB * (|o'| + B) outside its box, |o'| <= |M||o| + |c|;
        in world space that is |A| times as much;
      - o' = fl(M o + c) is off by <= 5u (|M||o| + |c|) (4 roundings + M, c rounded), which the world
        sees through A: <= 5u (kappa |o| + |A||c|);
      - d' = fl(M d) is off by <= 4u |M||d|; at the hit, t |d| <= |o| + W: <= 4u kappa (|o| + W).
    Total E <= alpha |o| + beta; with_box_slack moves the slab origins by (|o| + S) * _EB, so
    S = slack_o |o| + slack_abs with twice alpha and beta (second-order terms, margins) covers it."""
    absA, absM = np.abs(lin), np.abs(inv)
    a_n = absA.sum(axis=2).max(axis=1)
    m_n = absM.sum(axis=2).max(axis=1)
    kappa = np.einsum("nij,njk->nik", absA, absM).sum(axis=2).max(axis=1)
    c_n = np.abs(off).max(axis=1)
    alpha = _EB * a_n * m_n + 9.0 * _U * kappa
    beta = _EB * a_n * (c_n + bottom_abs) + 5.0 * _U * a_n * c_n + 4.0 * _U * kappa * world_abs
    slack_o = max(0.0, 2.0 * float(alpha.max()) / _EB - 1.0)
    slack_abs = 2.0 * float(beta.max()) / _EB + world_abs
    return slack_o, slack_abs


def _wrap_one(rays, a):
    """One result array in the caller's kind and leading shape (as _Rays.wrap does for Hits)."""
    if rays.kind == "numpy":
        return a.numpy().reshape(rays.shape)
    if rays.kind == "torch":
        return wp.to_torch(a).reshape(rays.shape)
    return a.reshape(rays.shape) if rays.shape != (rays.n,) else a


class Instances:
    """A two-level scene: ``build_instances([(accel, transform), ...])``. ``trace`` as Accel.trace
    (returns InstanceHits), ``trace_device`` for rays already on the device, ``update_transforms``,
    ``stats``, ``handle`` / ``handle_type`` / ``closest_fn`` / ``any_fn`` for user kernels (also
    reachable as the overloaded ``warp_accel.kernels.instances.instances_closest_hit(inst.handle, ...)``)."""

    kind = "instances"

    def __init__(self, items, device=None):
        items = list(items)
        if not items:
            raise ValueError("build_instances: no instances")
        accels, transforms = [], []
        for i, it in enumerate(items):
            if isinstance(it, Accel):
                it = (it, np.eye(4))
            if not (isinstance(it, (tuple, list)) and len(it) == 2):
                raise TypeError(f"instance {i}: expected (accel, transform), got {type(it).__name__}")
            a, t = it
            if isinstance(a, Instances):
                raise TypeError(f"instance {i}: nested Instances are not supported (instance a built structure)")
            if not isinstance(a, Accel):
                raise TypeError(f"instance {i}: expected a built structure (warp_accel.build(...)), "
                                f"got {type(a).__name__}")
            accels.append(a)
            transforms.append(t)
        devs = sorted({str(a.device) for a in accels})
        if len(devs) > 1:
            raise ValueError(f"instances live on different devices ({', '.join(devs)}); "
                             "build every structure on one device")
        self.device = wp.get_device(device) if device is not None else accels[0].device
        if str(self.device) != devs[0]:
            raise ValueError(f"the instanced structures are on {devs[0]}, not on the requested device {self.device}")
        kinds_ = sorted({a.kind for a in accels})
        if len(kinds_) > 1:
            raise ValueError(f"all instances must share one bottom kind, got {', '.join(kinds_)} "
                             "(build one Instances object per kind)")
        queries = {_bottom_queries(a) for a in {id(a): a for a in accels}.values()}
        if len(queries) > 1:
            raise ValueError(f"all {kinds_[0]} instances must use the same query variant (traversal); got "
                             f"{len(queries)} different ones")
        self.bottom_kind = kinds_[0]
        self.bottom_handle_type, bottom_closest, bottom_any = next(iter(queries))
        self.handle_type, self.closest_fn, self.any_fn = K.instance_queries(self.bottom_handle_type, bottom_closest,
                                                                           bottom_any)
        # the distinct bottom structures (by identity) and each instance's index among them
        index, self.bottoms = {}, []
        for a in accels:
            if id(a) not in index:
                index[id(a)] = len(self.bottoms)
                self.bottoms.append(a)
        self.instance_accels = accels
        self.bottom_of = np.array([index[id(a)] for a in accels], dtype=np.int32)
        self.num_instances = len(accels)
        self.stats = {"kind": self.kind, "bottom_kind": self.bottom_kind, "instances": self.num_instances,
                      "bottoms": len(self.bottoms), "device": str(self.device),
                      "triangles": int(sum(a.scene.num_triangles for a in accels)),
                      "top_builder": "Karras radix tree over 30-bit Morton codes, level-by-level refit"}
        self.arrays: dict[str, wp.array] = {}
        dev = self.device
        t0 = time.perf_counter()
        lin, trans, inv, off = self._check_all(transforms)  # bad input fails before anything compiles
        check_s = time.perf_counter() - t0
        wp.load_module(K, device=dev)
        wp.load_module(self._trace_kernel().module, device=dev)
        wp.synchronize_device(dev)
        t0 = time.perf_counter() - check_s  # build_seconds includes the transform checks
        self.arrays["bottoms"] = wp.array([a.handle for a in self.bottoms], dtype=self.bottom_handle_type, device=dev)
        lo = np.stack([_scene_box(b.scene)[0] for b in self.bottoms])
        hi = np.stack([_scene_box(b.scene)[1] for b in self.bottoms])
        self._bottom_abs = np.maximum(np.abs(lo), np.abs(hi)).max(axis=1).astype(np.float64)
        self._bottom_lo = wp.array(lo, dtype=wp.vec3, device=dev)
        self._bottom_hi = wp.array(hi, dtype=wp.vec3, device=dev)
        self._bottom_of = wp.array(self.bottom_of, dtype=int, device=dev)
        self._top(lin, trans, inv, off, "rebuild")
        wp.synchronize_device(dev)
        self.stats["build_seconds"] = time.perf_counter() - t0
        self.stats["pass_seconds"]["check_transforms"] = check_s
        self.stats["top_update"] = "build"
        self.stats["rebuild_sah"] = self.stats["top_sah"] = self.sah_cost()
        self.stats["memory_bytes"] = self.memory_bytes()
        self.stats["bottom_memory_bytes"] = int(sum(b.stats["memory_bytes"] for b in self.bottoms))
        self.stats["total_memory_bytes"] = self.stats["memory_bytes"] + self.stats["bottom_memory_bytes"]

    # ---------------------------------------------------------------- build
    def _check_all(self, transforms):
        if len(transforms) != self.num_instances:
            raise ValueError(f"{len(transforms)} transforms for {self.num_instances} instances")
        return _check_transforms(transforms)

    def _top(self, lin, trans, inv, off, mode):
        """(Re)builds or refits the top level from new transforms; returns the mode used."""
        dev, n = self.device, self.num_instances
        passes = {}

        def tick(name, t0):
            wp.synchronize_device(dev)
            passes[name] = passes.get(name, 0.0) + time.perf_counter() - t0

        t0 = time.perf_counter()
        lin_w = wp.array(lin, dtype=wp.mat33d, device=dev)
        trans_w = wp.array(trans, dtype=wp.vec3d, device=dev)
        wlo = wp.empty(n, dtype=wp.vec3, device=dev)
        whi = wp.empty(n, dtype=wp.vec3, device=dev)
        wp.launch(K.world_boxes, n, [lin_w, trans_w, self._bottom_of, self._bottom_lo, self._bottom_hi, wlo, whi],
                  device=dev)
        blo, bhi = wlo.numpy(), whi.numpy()
        if not (np.all(np.isfinite(blo)) and np.all(np.isfinite(bhi))):
            bad = int(np.flatnonzero(~(np.isfinite(blo).all(1) & np.isfinite(bhi).all(1)))[0])
            raise ValueError(f"instance {bad}: its world-space box overflows float32")
        world_abs = float(max(np.abs(blo).max(), np.abs(bhi).max()))
        slack_o, slack_abs = _slack(lin, inv, off, self._bottom_abs[self.bottom_of], world_abs)
        inv_w = wp.array(inv.astype(np.float32), dtype=wp.mat33, device=dev)
        off_w = wp.array(off.astype(np.float32), dtype=wp.vec3, device=dev)
        tick("world_boxes", t0)

        if mode == "rebuild":
            t0 = time.perf_counter()
            bounds = wp.array(np.array([np.inf] * 3 + [-np.inf] * 3, np.float32), dtype=float, device=dev)
            wp.launch(K.centroid_bounds, n, [wlo, whi, bounds], device=dev)
            keys = wp.empty(2 * n, dtype=int, device=dev)
            order = wp.empty(2 * n, dtype=int, device=dev)
            wp.launch(K.morton_codes, n, [wlo, whi, bounds, keys, order], device=dev)
            wp.utils.radix_sort_pairs(keys, order, n)
            tick("morton_sort", t0)
            t0 = time.perf_counter()
            nodes = wp.empty(max(n - 1, 0), dtype=K.TopNode, device=dev)
            depth = wp.zeros(max(n - 1, 0), dtype=int, device=dev)
            max_depth = 0
            if n > 1:
                parent = wp.full(n - 1, -1, dtype=int, device=dev)
                wp.launch(K.karras_tree, n - 1, [keys, n, nodes, parent], device=dev)
                md = wp.zeros(1, dtype=int, device=dev)
                wp.launch(K.node_depths, n - 1, [parent, depth, md], device=dev)
                max_depth = int(md.numpy()[0])
            if max_depth + 1 > MAX_TOP_DEPTH:
                raise RuntimeError(f"top-level tree depth {max_depth + 1} exceeds {MAX_TOP_DEPTH}")  # cannot happen
            tick("radix_tree", t0)
            self._order = order
            self._depth = depth
            self._max_depth = max_depth
            self.arrays["nodes"] = nodes
            self.arrays["depth"] = depth
            self.arrays["order"] = order
            self.arrays["leaf_lo"] = wp.empty(n, dtype=wp.vec3, device=dev)
            self.arrays["leaf_hi"] = wp.empty(n, dtype=wp.vec3, device=dev)
            self.arrays["leaf_inv"] = wp.empty(n, dtype=wp.mat33, device=dev)
            self.arrays["leaf_off"] = wp.empty(n, dtype=wp.vec3, device=dev)
            self.arrays["leaf_bottom"] = wp.empty(n, dtype=int, device=dev)
            self.arrays["leaf_inst"] = wp.empty(n, dtype=int, device=dev)
            self.arrays["root_box"] = wp.empty(2, dtype=wp.vec3, device=dev)

        t0 = time.perf_counter()
        A = self.arrays
        wp.launch(K.permute_leaves, n, [self._order, wlo, whi, inv_w, off_w, self._bottom_of, A["leaf_lo"],
                                        A["leaf_hi"], A["leaf_inv"], A["leaf_off"], A["leaf_bottom"], A["leaf_inst"]],
                  device=dev)
        if n > 1:
            for level in range(self._max_depth, -1, -1):
                wp.launch(K.refit_level, n - 1, [level, self._depth, A["nodes"], A["leaf_lo"], A["leaf_hi"]],
                          device=dev)
        root = 0 if n > 1 else -1
        wp.launch(K.root_box, 1, [A["nodes"], A["leaf_lo"], A["leaf_hi"], root, A["root_box"]], device=dev)
        tick("refit", t0)

        top = K.TopLevel()
        top.nodes = A["nodes"]
        top.root_box = A["root_box"]
        top.leaf_lo, top.leaf_hi = A["leaf_lo"], A["leaf_hi"]
        top.leaf_inv, top.leaf_off = A["leaf_inv"], A["leaf_off"]
        top.leaf_bottom, top.leaf_inst = A["leaf_bottom"], A["leaf_inst"]
        top.root = root
        top.num_nodes = 2 * n - 1
        top.slack_o = slack_o
        top.slack_abs = slack_abs
        h = self.handle_type()
        h.top = top
        h.bottoms = A["bottoms"]
        self.handle = h
        self._transforms = (lin, trans)
        self.stats.update(top_depth=self._max_depth + 1, slack_o=slack_o, slack_abs=slack_abs,
                          pass_seconds=passes)
        return mode

    def sah_cost(self) -> float:
        """Surface-area cost of the top tree (node and instance costs 1, relative to the root box):
        the quality measure of a refit against a rebuild."""
        n = self.num_instances
        if n == 1:
            return 1.0

        def area(lo, hi):
            e = np.maximum(hi - lo, 0.0).astype(np.float64)
            return 2.0 * (e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0])

        nodes = self.arrays["nodes"].numpy()
        rb = self.arrays["root_box"].numpy()
        root_area = area(rb[0], rb[1])
        if not root_area > 0.0:
            return float(2 * n - 1)
        lo = np.minimum(nodes["lo_l"], nodes["lo_r"])
        hi = np.maximum(nodes["hi_l"], nodes["hi_r"])
        leaves = area(self.arrays["leaf_lo"].numpy(), self.arrays["leaf_hi"].numpy()).sum()
        return float((area(lo, hi).sum() + leaves) / root_area)

    def update_transforms(self, transforms, mode: str = "auto"):
        """New transforms for the same instances (same count and order); bottoms are untouched.
        mode "refit": child boxes refitted in the kept topology; "rebuild": a new top tree; "auto":
        refit, then rebuild if the refit's SAH cost grew by more than 30% over the last rebuild's.
        stats["top_update"] says what happened and stats["update_seconds"] how long it took."""
        if mode not in ("auto", "refit", "rebuild"):
            raise ValueError(f"mode must be 'auto', 'refit' or 'rebuild', got {mode!r}")
        if not isinstance(transforms, np.ndarray):
            transforms = list(transforms)
        lin, trans, inv, off = self._check_all(transforms)
        wp.synchronize_device(self.device)
        t0 = time.perf_counter()
        done = self._top(lin, trans, inv, off, "refit" if mode in ("auto", "refit") else "rebuild")
        sah = None
        if mode == "auto" and self.num_instances > 1:
            sah = self.sah_cost()
            if sah > 1.3 * self.stats["rebuild_sah"]:
                done = "refit+rebuild"
                self._top(lin, trans, inv, off, "rebuild")
                sah = None
        wp.synchronize_device(self.device)
        self.stats["update_seconds"] = time.perf_counter() - t0
        self.stats["top_update"] = done
        if done != "refit":
            self.stats["rebuild_sah"] = self.sah_cost()
        self.stats["top_sah"] = sah if sah is not None else self.sah_cost()
        self.stats["memory_bytes"] = self.memory_bytes()
        return self

    # ---------------------------------------------------------------- memory, transforms
    def memory_bytes(self) -> int:
        """Exact bytes of the top level (nodes, per-leaf data, bottom handles); bottoms not included
        (stats['bottom_memory_bytes'])."""
        seen, total = set(), 0
        for a in self.arrays.values():
            if a is None or id(a) in seen:
                continue
            seen.add(id(a))
            total += a.size * wp.types.type_size_in_bytes(a.dtype)
        return int(total)

    @property
    def transforms(self) -> np.ndarray:
        """(n, 4, 4) float64: the current transforms."""
        lin, trans = self._transforms
        out = np.zeros((self.num_instances, 4, 4))
        out[:, :3, :3] = lin
        out[:, :3, 3] = trans
        out[:, 3, 3] = 1.0
        return out

    def flatten(self) -> Scene:
        """The same scene as one mesh: each instance's vertices through its transform in float64,
        rounded to float32, concatenated in instance order (mesh id = instance index). Triangle k of
        instance i is triangle ``offsets[i] + k`` with ``offsets = inst.triangle_offsets()``."""
        lin, trans = self._transforms
        meshes = []
        for i, a in enumerate(self.instance_accels):
            v = a.scene.vertices.astype(np.float64) @ lin[i].T + trans[i]
            meshes.append((v, a.scene.faces))
        return Scene.from_meshes(meshes, name=f"flattened {self.num_instances} instances",
                                 names=[f"instance{i}" for i in range(self.num_instances)])

    def triangle_offsets(self) -> np.ndarray:
        counts = np.array([a.scene.num_triangles for a in self.instance_accels], dtype=np.int64)
        return np.concatenate([[0], np.cumsum(counts)[:-1]])

    # ---------------------------------------------------------------- tracing
    def _trace_kernel(self):
        key = ("instances", self.handle_type, self.closest_fn, self.any_fn)
        cache = Accel._kernel_cache
        if key not in cache:
            cache[key] = make_trace_kernel(self.handle_type, self.closest_fn, self.any_fn, with_instance=True)
        return cache[key]

    def trace(self, origins, directions, tmin=0.0, tmax=np.inf, any_hit=False, threads=None,
              validate=True) -> InstanceHits:
        """As Accel.trace: rays (..., 3) as numpy / wp.array / torch, results in the same kind and
        leading shape; t in units of the given (world) direction; plus ``instance``."""
        rays = _Rays(origins, directions, tmin, tmax, self.device)
        n, dev = rays.n, self.device
        arrays = {k: wp.empty(n, dtype=dt, device=dev) for k, dt in
                  (("t", float), ("prim", int), ("instance", int), ("u", float), ("v", float), ("cost", int),
                   ("tests", int))}
        bad = new_bad_ray_record(dev) if validate else None
        capped = self.trace_device(rays.o, rays.d, rays.t0, rays.t1, any_hit, arrays, threads, flags=bad)
        if validate and n:
            raise_for_bad_rays(bad, rays)
        inst = arrays.pop("instance")
        base = rays.wrap(arrays)
        fields = {k: getattr(base, k) for k in ("t", "prim", "u", "v", "cost", "tests")}
        return InstanceHits(**fields, instance=_wrap_one(rays, inst), capped=capped)

    def trace_device(self, o, d, t0, t1, any_hit, out, threads=None, flags=None):
        """Rays already on the device into ``out`` (dict of t, prim, instance, u, v, cost[, tests]
        arrays): no validation or copies (what the benchmark times)."""
        if "instance" not in out:
            out["instance"] = wp.empty(o.shape[0], dtype=int, device=self.device)
        flags = launch_trace(self._trace_kernel(), self.handle, self.device, o, d, t0, t1, any_hit, out, threads,
                             flags)
        return note_capped(self, flags)

    def __repr__(self):
        return (f"<instances of {self.bottom_kind}: {self.num_instances} instances of {len(self.bottoms)} structures, "
                f"top level {self.stats.get('memory_bytes', 0) / 2**20:.3f} MiB>")


def build_instances(items, device=None) -> Instances:
    """A two-level scene from ``[(accel, transform), ...]`` (transform: 4x4 or 3x4 affine, numpy-like;
    a bare accel means the identity). All structures must be of one kind, built on one device."""
    return Instances(items, device=device)
