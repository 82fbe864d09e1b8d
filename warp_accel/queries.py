"""Point and counting queries on a built BVH: closest point, hits along a ray, inside/outside, signed
distance. numpy in (any leading shape (..., 3), any float dtype, converted to float32), numpy out in the
same leading shape. The in-kernel versions (``@wp.func`` on ``accel.handle``) are in
``warp_accel.kernels.queries``: bvh_closest_point, bvh_count_hits, bvh_contains, bvh_signed_distance.

    from warp_accel.queries import closest_point, count_hits, contains, signed_distance
    accel = wa.build(scene, "bvh")
    cp = closest_point(accel, points)            # cp.distance, cp.prim, cp.u, cp.v, cp.point
    n = count_hits(accel, origins, directions).count
    inside = contains(accel, points).inside      # closed meshes only (ValueError otherwise)
    sd = signed_distance(accel, points).distance # negative inside

Conventions:
- ``closest_point``: the triangle at the smallest distance (the first found of equally close ones),
  if its reported float32 distance is <= max_dist; prim is the original triangle index (-1 and
  distance +inf when none is within max_dist); u, v weight vertices 0 and 1 as
  ``wp.mesh_eval_position``. The distance is computed in float64 from the stored float32 triangle and
  rounded once. With ``triangle_test="fast"`` the triangle is the stored
  (v0, v0 + e1, v0 + e2), e rounded to float32 (within 2^-24 of the edge length of the original).
- ``count_hits``: triangles hit at tmin <= t < tmax by the build's own triangle test (what ``trace``
  tests; watertight or fast), each counted once. A ray exactly through a shared edge or vertex counts
  every triangle there (the watertight test accepts the edge in each of them); ``contains`` re-casts
  such rays.
- ``contains``: ray parity along 8 fixed directions. Tie rule: a cast is discarded, and the next
  direction cast, when a triangle it crosses at t >= 0 may be counted wrongly by rounding: it meets an
  edge or a vertex exactly (a zero edge function of the watertight test; for the fast layout, within
  its decoding error), or the sign of t is uncertain: the point lies within eps of the triangle's plane
  (eps = 2^-20 (max|p| + max|scene coordinate|)), widened by the plane's possible tilt at the hit
  distance (grazing rays, thin triangles), or the plane is degenerate. The first clean cast decides
  (``casts`` says which, 1..8); a clean cast's count is exact for the closed mesh up to a perturbation
  of about eps. When all 8 casts tie (``casts == 0``) the majority of their parities decides, half or
  more counting as inside: in the tests that happened only for points within eps of the surface,
  whose side is not defined at float32 precision.
- Open meshes: parity means nothing there. The mesh is checked once (cached on ``accel.scene``): closed
  means every edge, by bit-identical vertex positions, is used by an even number of triangles
  (zero-length edges ignored). ``contains`` / ``signed_distance`` raise ValueError on an open mesh
  unless ``allow_open=True``, which warns (UserWarning) and returns the parity anyway: undefined.
- Bad input raises: TypeError for a structure other than "bvh" or non-float arrays, ValueError for
  shapes, NaN/inf points or rays, zero directions, max_dist < 0 or NaN, tmin < 0, tmin > tmax, NaN tmin
  or tmax.
- ``threads``: host threads on the CPU (default all cores, as ``trace``); results do not depend on it."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import warp as wp

from . import parallel
from .accel import check_vec3_array


@dataclass
class ClosestPoints:
    """Per point: distance (+inf when none within max_dist), prim (original triangle, -1), u, v (weights of
    vertices 0 and 1), point (..., 3); visits and tests: nodes visited and triangles measured."""

    distance: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    point: np.ndarray
    visits: np.ndarray
    tests: np.ndarray


@dataclass
class HitCounts:
    count: np.ndarray  # int32 per ray


@dataclass
class Containment:
    """inside: bool per point; casts: the clean cast that decided (1..8), 0 when all tied (see the tie rule)."""

    inside: np.ndarray
    casts: np.ndarray


@dataclass
class SignedDistances:
    """distance: closest distance, negative inside; inside: bool; prim, u, v, point as ClosestPoints."""

    distance: np.ndarray
    inside: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    point: np.ndarray


def _kernels():
    from .kernels import queries as Q

    return Q


def _check_accel(accel):
    from .bvh import BvhAccel

    if not isinstance(accel, BvhAccel):
        raise TypeError(f"point queries need a 'bvh' structure (warp_accel.build(scene, 'bvh')), got "
                        f"{getattr(accel, 'kind', type(accel).__name__)!r}")
    h = accel.handle
    if accel.keeps_wide() and h.num_wnodes > 0:
        return 0
    if accel.keeps_binary() and h.num_nodes > 0:
        return 1
    raise ValueError("this bvh build kept neither tree (no nodes)")


def _vec3(x, name):
    """(float32 (n, 3) contiguous, leading shape); checks dtype, shape and finiteness."""
    if isinstance(x, wp.array):
        x = x.numpy()
    a = check_vec3_array(np.asarray(x), name)
    shape = a.shape[:-1]
    with np.errstate(over="ignore"):
        flat = np.ascontiguousarray(a.reshape(-1, 3), dtype=np.float32)
    bad = ~np.isfinite(flat).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        where = tuple(int(i) for i in np.unravel_index(first, shape)) if len(shape) > 1 else first
        what = "NaN or inf" if not np.isfinite(a.reshape(-1, 3)[first]).all() else "values beyond float32"
        raise ValueError(f"{name} contain {what} ({int(bad.sum())} of them; first at {where})")
    return flat, shape


def _interval(x, name, shape, n):
    a = np.asarray(x)
    if a.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a number or an array of numbers, got dtype {a.dtype}")
    if a.ndim == 0:
        return np.full(n, float(a), np.float32)
    if a.shape != tuple(shape):
        raise ValueError(f"{name} must be a scalar or have the rays' leading shape {tuple(shape)}, got {a.shape}")
    return np.ascontiguousarray(a.reshape(-1), dtype=np.float32)


def _run(kernel, n, args_before, args_after, accel, threads):
    """One launch per host thread over interleaved blocks (parallel.run_interleaved), as trace does."""
    Q = _kernels()
    dev = accel.device
    wp.load_module(Q, device=dev)  # compiled before the threads start
    block = int(Q.BLOCK)
    n_blocks = (n + block - 1) // block

    def launch(first, stride, count):
        wp.launch(kernel, count * block, args_before + [first, stride] + args_after, device=dev)

    parallel.run_interleaved(launch, n_blocks, threads if dev.is_cpu else 1)
    wp.synchronize_device(dev)


def _dev_vec3(flat, dev):
    return wp.array(flat, dtype=wp.vec3, device=dev)


def _point_query(accel, points, max_dist, threads, signed):
    tree = _check_accel(accel)
    Q = _kernels()
    md = np.asarray(max_dist)
    if md.ndim != 0 or md.dtype.kind not in "fiu":
        raise TypeError(f"max_dist must be a number, got {max_dist!r}")
    md = float(md)
    if not (md >= 0.0):
        raise ValueError(f"max_dist must be >= 0 (inf allowed), got {md!r}")
    flat, shape = _vec3(points, "points")
    n = len(flat)
    dev = accel.device
    out = dict(distance=wp.empty(n, dtype=float, device=dev), prim=wp.empty(n, dtype=int, device=dev),
               u=wp.empty(n, dtype=float, device=dev), v=wp.empty(n, dtype=float, device=dev),
               point=wp.empty(n, dtype=wp.vec3, device=dev), inside=wp.zeros(max(n, 1), dtype=int, device=dev),
               visits=wp.empty(n, dtype=int, device=dev), tests=wp.empty(n, dtype=int, device=dev))
    if n:
        p = _dev_vec3(flat, dev)
        _run(Q.closest_point_kernel, n, [accel.handle, p, md, tree, 1 if signed else 0],
             [out["distance"], out["prim"], out["u"], out["v"], out["point"], out["inside"], out["visits"],
              out["tests"]], accel, threads)
    res = {k: a.numpy()[:n] for k, a in out.items()}
    for k in res:
        res[k] = res[k].reshape(shape + ((3,) if k == "point" else ()))
    return res


def closest_point(accel, points, max_dist=np.inf, threads=None) -> ClosestPoints:
    """Closest point of the mesh to each point within max_dist (inclusive); see the module docstring."""
    r = _point_query(accel, points, max_dist, threads, signed=False)
    return ClosestPoints(distance=r["distance"], prim=r["prim"], u=r["u"], v=r["v"], point=r["point"],
                         visits=r["visits"], tests=r["tests"])


def count_hits(accel, origins, directions, tmin=0.0, tmax=np.inf, threads=None) -> HitCounts:
    """Number of triangles each ray hits at tmin <= t < tmax (the build's triangle test; each once).
    tmin, tmax: scalars or arrays of the rays' leading shape."""
    tree = _check_accel(accel)
    Q = _kernels()
    o, shape = _vec3(origins, "origins")
    d, dshape = _vec3(directions, "directions")
    if dshape != shape:
        raise ValueError(f"origins and directions must have the same leading shape, got {shape} and {dshape}")
    n = len(o)
    zero = ~(d != 0.0).any(axis=1)
    if zero.any():
        raise ValueError(f"directions contain {int(zero.sum())} zero vectors (first at {int(np.flatnonzero(zero)[0])})")
    t0 = _interval(tmin, "tmin", shape, n)
    t1 = _interval(tmax, "tmax", shape, n)
    for name, t in (("tmin", t0), ("tmax", t1)):
        if np.isnan(t).any():
            raise ValueError(f"{name} is NaN (first at {int(np.flatnonzero(np.isnan(t))[0])})")
    if (t0 < 0.0).any():
        raise ValueError(f"tmin must be >= 0, got {float(t0[np.flatnonzero(t0 < 0)[0]])!r}")
    if (t0 > t1).any():
        i = int(np.flatnonzero(t0 > t1)[0])
        raise ValueError(f"tmin > tmax (ray {i}: {float(t0[i])!r} > {float(t1[i])!r})")
    dev = accel.device
    count = wp.zeros(max(n, 1), dtype=int, device=dev)
    if n:
        _run(Q.count_hits_kernel, n, [accel.handle, _dev_vec3(o, dev), _dev_vec3(d, dev),
                                      wp.array(t0, dtype=float, device=dev), wp.array(t1, dtype=float, device=dev),
                                      tree], [count], accel, threads)
    return HitCounts(count=count.numpy()[:n].reshape(shape))


def mesh_closed_info(accel) -> dict:
    """{'closed': bool, 'odd_edges': int}: edges by bit-identical vertex positions (-0.0 == 0.0),
    zero-length ones ignored; closed when every edge is used by an even number of triangles. Computed
    once and cached on the structure's scene (``accel.scene``: scenes do not change; after
    ``accel.update(...)`` the structure holds a new scene, which is checked again)."""
    scene = accel.scene
    cache = getattr(scene, "_closed_info", None)
    # Scene.with_vertices copies a scene's attributes: the cache holds the arrays it was computed on
    # (the same objects as the scene's, no copy) and counts only while they are the scene's
    if cache is not None and cache[0] is scene.vertices and cache[1] is scene.faces:
        info = cache[2]
    else:
        v = np.ascontiguousarray(scene.vertices + np.float32(0.0))  # -0.0 -> +0.0
        _, vid = np.unique(v.view(np.dtype((np.void, 12))).reshape(-1), return_inverse=True)
        f = vid.reshape(-1)[scene.faces]
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).astype(np.int64)
        e = e[e[:, 0] != e[:, 1]]
        e.sort(axis=1)
        _, counts = np.unique(e[:, 0] * (int(vid.max()) + 1) + e[:, 1], return_counts=True)
        odd = int((counts % 2 == 1).sum())
        info = {"closed": odd == 0, "odd_edges": odd}
        scene._closed_info = (scene.vertices, scene.faces, info)
    return dict(info)


def _require_closed(accel, allow_open, what):
    info = mesh_closed_info(accel)
    if info["closed"]:
        return
    msg = (f"{what}: the mesh is open ({info['odd_edges']} edges used by an odd number of triangles, e.g. a "
           f"boundary; edges by bit-identical vertex positions, so a mesh closed only up to a tolerance needs "
           f"its vertices merged); inside/outside by ray parity is undefined there")
    if not allow_open:
        raise ValueError(msg + " (allow_open=True returns the parity anyway)")
    warnings.warn(msg + "; returning the parity anyway (allow_open=True)", UserWarning, stacklevel=3)


def contains(accel, points, allow_open=False, threads=None) -> Containment:
    """Inside / outside of a closed mesh by ray parity with the tie rule of the module docstring."""
    tree = _check_accel(accel)
    Q = _kernels()
    flat, shape = _vec3(points, "points")
    _require_closed(accel, allow_open, "contains")
    n = len(flat)
    dev = accel.device
    inside = wp.zeros(max(n, 1), dtype=int, device=dev)
    casts = wp.zeros(max(n, 1), dtype=int, device=dev)
    if n:
        _run(Q.contains_kernel, n, [accel.handle, _dev_vec3(flat, dev), tree], [inside, casts], accel, threads)
    return Containment(inside=inside.numpy()[:n].reshape(shape) != 0, casts=casts.numpy()[:n].reshape(shape))


def signed_distance(accel, points, max_dist=np.inf, allow_open=False, threads=None) -> SignedDistances:
    """Closest distance, negative inside (contains); +-inf where nothing is within max_dist."""
    _check_accel(accel)
    _vec3(points, "points")  # input errors before the open-mesh one
    _require_closed(accel, allow_open, "signed_distance")
    r = _point_query(accel, points, max_dist, threads, signed=True)
    return SignedDistances(distance=r["distance"], inside=r["inside"] != 0, prim=r["prim"], u=r["u"], v=r["v"],
                           point=r["point"])
