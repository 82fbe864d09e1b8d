"""Ray generators, all run as Warp kernels (kernels/rays.py) and returned as numpy arrays:

    o, d = camera_rays(scene, 320, 240)                    # pinhole, defaults from the scene box
    hits = accel.trace(o, d)
    so, sd, stmax, smask = shadow_rays(scene, hits, o, d)  # to default_light(scene)
    do, dd, dmask = diffuse_rays(scene, hits, o, d, seed=1) # cosine-weighted bounces
    ro, rd = random_rays(scene, 100000, seed=0)            # incoherent

Directions are unit length except for shadow rays (light - origin, so t = 1 is the light).
Secondary rays start on the hit triangle (point from the barycentrics) offset along the geometric
normal, on the side the incoming ray came from, by eps (default 1e-5 x scene diagonal) plus a few
ulps of the coordinates. Procedural scenes may carry ``view`` and ``light`` attributes; they are
used as defaults when present."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .kernels import rays as K
from .scene import Scene

EPS_REL = 1.0e-5  # secondary-ray offset, relative to the scene diagonal
SHADOW_TMAX = 1.0 - 1.0e-5  # stop just short of the light (t = 1)


def _check_scene(scene):
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a warp_accel.Scene, got {type(scene).__name__}")


def _vec(x, name):
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {x!r}")
    return a


def _box(scene):
    lo, hi = scene.bounds
    lo, hi = lo.astype(np.float64), hi.astype(np.float64)
    return lo, hi, 0.5 * (lo + hi), max(float(np.linalg.norm(hi - lo)), 1e-30)


def _seed(seed):
    return int(seed) % (2**31 - 1)


def _unit_axis_perp(up):
    """Indices of the two world axes most perpendicular to ``up`` (the horizontal axes)."""
    order = np.argsort(np.abs(up))
    return order[:2]


def default_view(scene: Scene, inside=False, up=(0.0, 1.0, 0.0), fov=60.0, aspect=4.0 / 3.0):
    """(eye, target, up) from the scene box. Outside: back along a box diagonal, far enough that the
    bounding sphere fits the field of view. Inside: the box centre raised by 10% of the height,
    looking along the longest horizontal axis."""
    lo, hi, c, diag = _box(scene)
    up = _vec(up, "up")
    up = up / np.linalg.norm(up)
    if inside:
        ext = hi - lo
        eye = c + 0.1 * float(np.dot(ext, np.abs(up))) * up
        h = _unit_axis_perp(up)
        k = h[np.argmax(ext[h])]
        fwd = np.zeros(3)
        fwd[k] = 1.0
        return eye, eye + max(ext[k], 1e-30) * fwd, up
    radius = 0.5 * diag
    half = math.radians(fov) / 2.0
    half = min(half, math.atan(math.tan(half) * aspect))  # the narrower of vertical/horizontal
    dist = 1.1 * radius / math.sin(half)
    back = np.array([1.0, 0.8, 1.2])
    back -= 0.0 * up
    return c + dist * back / np.linalg.norm(back), c, up


def camera_rays(scene: Scene, width=320, height=240, eye=None, target=None, up=None, fov=60.0, inside=None,
                device=None):
    """Pinhole camera: (origins, directions), (width*height, 3) float32, unit directions, row-major
    pixels with row 0 at the top. ``fov`` is the vertical field of view in degrees. Without eye and
    target, the scene's own ``view`` is used if it has one (and inside is None), else
    ``default_view(scene, inside)``."""
    _check_scene(scene)
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise ValueError(f"width and height must be positive, got {width}x{height}")
    if not (0.0 < float(fov) < 180.0):
        raise ValueError(f"fov must be in (0, 180) degrees, got {fov}")
    aspect = width / height
    view = getattr(scene, "view", None)
    if eye is None and target is None and inside is None and view:
        eye, target = view["eye"], view["target"]
        up = view.get("up", up) if up is None else up
    up = (0.0, 1.0, 0.0) if up is None else up
    if eye is None or target is None:
        e, t, _ = default_view(scene, bool(inside), up, fov, aspect)
        eye = e if eye is None else eye
        target = t if target is None else target
    eye, target, up = _vec(eye, "eye"), _vec(target, "target"), _vec(up, "up")
    fwd = target - eye
    if not np.linalg.norm(fwd) > 0:
        raise ValueError("eye and target coincide")
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-6 * np.linalg.norm(up):  # looking along up: pick another up
        right = np.cross(fwd, [0.0, 0.0, 1.0] if abs(fwd[2]) < 0.9 else [1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    th = math.tan(math.radians(fov) / 2.0)
    n = width * height
    dev = wp.get_device(device)
    o = wp.empty(n, dtype=wp.vec3, device=dev)
    d = wp.empty(n, dtype=wp.vec3, device=dev)
    wp.launch(K.camera_kernel, n, [wp.vec3(*eye), wp.vec3(*(right * th * aspect)), wp.vec3(*(true_up * th)),
                                   wp.vec3(*fwd), width, height, o, d], device=dev)
    return o.numpy(), d.numpy()


def default_light(scene: Scene, inside=False):
    """A point light: the scene's own ``light`` if it has one; else, inside, below the top of the
    box (y up); outside, above and in front of the box."""
    _check_scene(scene)
    light = getattr(scene, "light", None)
    if light is not None:
        return np.asarray(light, dtype=np.float64)
    lo, hi, c, diag = _box(scene)
    if inside:
        return c + np.array([0.0, 0.4 * (hi[1] - lo[1]), 0.0])
    return c + diag * np.array([0.3, 1.0, 0.5])


def _hit_arrays(scene, hits, origins, directions, dev):
    prim = np.asarray(hits.prim)
    n = prim.shape[0]
    o = np.ascontiguousarray(origins, dtype=np.float32)
    d = np.ascontiguousarray(directions, dtype=np.float32)
    if o.shape != (n, 3) or d.shape != (n, 3):
        raise ValueError(f"origins and directions must have shape ({n}, 3) like the hits, got {o.shape}, {d.shape}")
    if n and prim.max() >= scene.num_triangles:
        raise ValueError("hits.prim indexes a triangle the scene does not have (hits from another scene?)")
    return (
        n,
        scene.tri_verts_array(dev),
        wp.array(prim.astype(np.int32), dtype=int, device=dev),
        wp.array(np.asarray(hits.u, dtype=np.float32), dtype=float, device=dev),
        wp.array(np.asarray(hits.v, dtype=np.float32), dtype=float, device=dev),
        wp.array(o, dtype=wp.vec3, device=dev),
        wp.array(d, dtype=wp.vec3, device=dev),
    )


def _eps(scene, eps):
    if eps is None:
        return EPS_REL * _box(scene)[3]
    eps = float(eps)
    if not (eps >= 0.0 and math.isfinite(eps)):
        raise ValueError(f"eps must be finite and >= 0, got {eps}")
    return eps


def shadow_rays(scene: Scene, hits, origins, directions, light=None, eps=None, compact=True, device=None):
    """Shadow rays from the hit points of (hits, origins, directions) to a point light.
    Returns (origins, directions, tmax, mask): direction = light - origin (not normalised), so
    tmax = 1 - 1e-5 ends just before the light; trace with any_hit=True. mask (N,) bool marks the
    input rays that hit. compact=True returns only those rays; compact=False returns N rays where
    the misses have tmax = 0 (they never hit)."""
    _check_scene(scene)
    dev = wp.get_device(device)
    light = default_light(scene) if light is None else _vec(light, "light")
    n, verts, prim, hu, hv, io, idr = _hit_arrays(scene, hits, origins, directions, dev)
    o = wp.empty(n, dtype=wp.vec3, device=dev)
    d = wp.empty(n, dtype=wp.vec3, device=dev)
    tmax = wp.empty(n, dtype=float, device=dev)
    mask = wp.empty(n, dtype=wp.int32, device=dev)
    if n:
        wp.launch(K.shadow_kernel, n, [verts, prim, hu, hv, io, idr, wp.vec3(*light), _eps(scene, eps),
                                       SHADOW_TMAX, o, d, tmax, mask], device=dev)
    o, d, tmax, m = o.numpy(), d.numpy(), tmax.numpy(), mask.numpy().astype(bool)
    if compact:
        return o[m], d[m], tmax[m], m
    return o, d, tmax, m


def diffuse_rays(scene: Scene, hits, origins, directions, seed=0, eps=None, compact=True, return_normals=False,
                 device=None):
    """Cosine-weighted diffuse bounces around the geometric normal that faces the incoming ray,
    from the hit points of (hits, origins, directions). Returns (origins, directions, mask) (plus
    the unit normals with return_normals=True); mask (N,) bool marks the input rays that hit.
    compact=True returns only those rays; compact=False returns N rays, the misses copied from the
    input. Deterministic by seed."""
    _check_scene(scene)
    dev = wp.get_device(device)
    n, verts, prim, hu, hv, io, idr = _hit_arrays(scene, hits, origins, directions, dev)
    o = wp.empty(n, dtype=wp.vec3, device=dev)
    d = wp.empty(n, dtype=wp.vec3, device=dev)
    nrm = wp.empty(n, dtype=wp.vec3, device=dev)
    mask = wp.empty(n, dtype=wp.int32, device=dev)
    if n:
        wp.launch(K.diffuse_kernel, n, [verts, prim, hu, hv, io, idr, _eps(scene, eps), _seed(seed),
                                        o, d, nrm, mask], device=dev)
    o, d, nrm, m = o.numpy(), d.numpy(), nrm.numpy(), mask.numpy().astype(bool)
    if compact:
        o, d, nrm = o[m], d[m], nrm[m]
    return (o, d, m, nrm) if return_normals else (o, d, m)


def random_rays(scene: Scene, n, seed=0, enlarge=0.05, device=None):
    """n incoherent rays: origins uniform in the scene box enlarged by ``enlarge`` x diagonal on
    every side, unit directions uniform on the sphere. Deterministic by seed."""
    _check_scene(scene)
    n = int(n)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    lo, hi, _, diag = _box(scene)
    pad = float(enlarge) * diag
    dev = wp.get_device(device)
    o = wp.empty(n, dtype=wp.vec3, device=dev)
    d = wp.empty(n, dtype=wp.vec3, device=dev)
    if n:
        wp.launch(K.random_kernel, n, [wp.vec3(*(lo - pad)), wp.vec3(*(hi + pad)), _seed(seed), o, d], device=dev)
    return o.numpy(), d.numpy()
