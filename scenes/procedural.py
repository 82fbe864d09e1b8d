"""Procedural test scenes, generated with numpy and deterministic by seed.

    from warp_accel.scenes.procedural import make_scene, SCENE_NAMES, default_scene, with_degenerates
    scene = make_scene("room", seed=0)

Each scene is a ``warp_accel.Scene`` with two extra attributes used by the ray generators:
``view`` (dict eye/target/up, or None for the box-derived default) and ``light`` (a point light
position, or None)."""

from __future__ import annotations

import numpy as np

from warp_accel.scene import Scene

SCENE_NAMES = ("sphere", "stadium", "soup", "slivers", "flat", "room")


# ---------------------------------------------------------------- mesh helpers


def _dedupe(v, f):
    """Merges bit-identical vertices so that shared edges share indices (watertight by index)."""
    v = np.ascontiguousarray(v, dtype=np.float32)
    uniq, inv = np.unique(v, axis=0, return_inverse=True)
    return uniq, inv.reshape(-1)[f].astype(np.int32)


def _concat(parts):
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(np.asarray(v, dtype=np.float64))
        fs.append(np.asarray(f, dtype=np.int64) + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def icosphere(subdivisions=3):
    """Unit icosphere, outward CCW faces, shared vertices (closed, watertight)."""
    t = (1.0 + 5.0**0.5) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0],
                  [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
                  [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
                  [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
                  [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                  [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(int(subdivisions)):
        edges = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(-1, 3) + len(v)  # midpoints of edges (0,1), (1,2), (2,0)
        v = np.vstack([v, mid])
        a, b, c = f.T
        m0, m1, m2 = m.T
        f = np.concatenate([np.stack([a, m0, m2], 1), np.stack([b, m1, m0], 1),
                            np.stack([c, m2, m1], 1), np.stack([m0, m1, m2], 1)])
    return v, f


def box_mesh(lo, hi, res=(1, 1, 1), inward=False):
    """Closed axis-aligned box, each face a grid of res cells per axis (shared vertices)."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    parts = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        nb, nc = int(res[b]), int(res[c])
        # same formula on every face, so coordinates on shared edges are bit-identical
        sb = lo[b] + (hi[b] - lo[b]) * (np.arange(nb + 1) / nb)
        sc = lo[c] + (hi[c] - lo[c]) * (np.arange(nc + 1) / nc)
        gb, gc = np.meshgrid(sb, sc, indexing="ij")
        for side, val in ((-1, lo[a]), (1, hi[a])):
            v = np.zeros(((nb + 1) * (nc + 1), 3))
            v[:, a] = val
            v[:, b] = gb.reshape(-1)
            v[:, c] = gc.reshape(-1)
            i, j = np.meshgrid(np.arange(nb), np.arange(nc), indexing="ij")
            i, j = i.reshape(-1), j.reshape(-1)
            p00 = i * (nc + 1) + j
            p10 = (i + 1) * (nc + 1) + j
            p11 = (i + 1) * (nc + 1) + j + 1
            p01 = i * (nc + 1) + j + 1
            f = np.concatenate([np.stack([p00, p10, p11], 1), np.stack([p00, p11, p01], 1)])
            if (side < 0) != inward:  # CCW around +e_a; flip for outward -a or inward +a
                f = f[:, ::-1]
            parts.append((v, f))
    v, f = _concat(parts)
    return _dedupe(v, f)


def torus(center, major, minor, n_major=24, n_minor=12, axis=2):
    """Closed torus around ``axis`` through ``center``."""
    u = 2 * np.pi * np.arange(n_major) / n_major
    w = 2 * np.pi * np.arange(n_minor) / n_minor
    uu, ww = np.meshgrid(u, w, indexing="ij")
    r = major + minor * np.cos(ww)
    local = np.stack([r * np.cos(uu), r * np.sin(uu), minor * np.sin(ww)], -1).reshape(-1, 3)
    perm = {2: [0, 1, 2], 0: [2, 0, 1], 1: [1, 2, 0]}[axis]
    v = local[:, perm] + np.asarray(center, dtype=np.float64)
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    i, j = i.reshape(-1), j.reshape(-1)
    i1, j1 = (i + 1) % n_major, (j + 1) % n_minor
    p = lambda a, b: a * n_minor + b  # noqa: E731
    f = np.concatenate([np.stack([p(i, j), p(i1, j), p(i1, j1)], 1), np.stack([p(i, j), p(i1, j1), p(i, j1)], 1)])
    return v, f


def _make(v, f, name, view=None, light=None):
    s = Scene(np.asarray(v, dtype=np.float32), np.asarray(f, dtype=np.int32), name=name)
    s.view = view
    s.light = None if light is None else tuple(float(x) for x in light)
    return s


# ---------------------------------------------------------------- the scenes


def sphere(seed=0, subdivisions=4, radius=1.0, center=(0.0, 0.0, 0.0)):
    """Closed icosphere (20*4^subdivisions triangles); the seed only rotates it."""
    v, f = icosphere(subdivisions)
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    if seed:
        v = v @ q.T
    return _make(v * radius + np.asarray(center), f, f"sphere{subdivisions}")


def teapot_like(subdivisions=4):
    """A small dense teapot-ish object (~1 unit wide, resting on y = 0): squashed sphere body,
    torus handle, tilted tube spout, sphere knob."""
    parts = []
    bv, bf = icosphere(subdivisions)
    parts.append((bv * [0.5, 0.35, 0.5] + [0, 0.36, 0], bf))
    parts.append(torus((-0.55, 0.4, 0.0), 0.17, 0.04, 32, 12, axis=2))
    kv, kf = icosphere(max(subdivisions - 2, 1))
    parts.append((kv * 0.07 + [0, 0.75, 0], kf))
    # spout: a closed tube (capped cylinder) tilted up and away in +x
    n, m = 24, 12
    ang = 2 * np.pi * np.arange(n) / n
    s = np.linspace(0.0, 1.0, m + 1)
    ss, aa = np.meshgrid(s, ang, indexing="ij")
    rad = 0.08 - 0.04 * ss
    axis = np.array([0.6, 0.5, 0.0]) / np.linalg.norm([0.6, 0.5, 0.0])
    e1 = np.array([-axis[1], axis[0], 0.0])
    e2 = np.array([0.0, 0.0, 1.0])
    base = np.array([0.35, 0.3, 0.0])
    pts = (base + 0.45 * ss[..., None] * axis
           + rad[..., None] * (np.cos(aa)[..., None] * e1 + np.sin(aa)[..., None] * e2)).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(m), np.arange(n), indexing="ij")
    i, j = i.reshape(-1), j.reshape(-1)
    j1 = (j + 1) % n
    p = lambda a, b: a * n + b  # noqa: E731
    f = np.concatenate([np.stack([p(i, j), p(i + 1, j), p(i + 1, j1)], 1), np.stack([p(i, j), p(i + 1, j1), p(i, j1)], 1)])
    c0, c1 = len(pts), len(pts) + 1
    pts = np.vstack([pts, base, base + 0.45 * axis])
    jj = np.arange(n)
    caps = np.concatenate([np.stack([np.full(n, c0), (jj + 1) % n, jj], 1),
                           np.stack([np.full(n, c1), m * n + jj, m * n + (jj + 1) % n], 1)])
    parts.append((pts, np.concatenate([f, caps])))
    v, f = _concat(parts)
    return v, f


def stadium(seed=0, subdivisions=4, ratio=1000.0):
    """Teapot in a stadium: a ~1-unit dense object on the floor of a closed box ``ratio`` times larger
    (12 triangles). The seed rotates the object about y."""
    v, f = teapot_like(subdivisions)
    a = np.random.default_rng(seed).uniform(0, 2 * np.pi) if seed else 0.0
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    v = v @ rot.T + [0.0, 1e-3, 0.0]  # lifted off the floor: no coplanar contact
    h = ratio / 2.0
    bv, bf = box_mesh((-h, 0.0, -h), (h, 0.4 * ratio, h), inward=True)
    v, f = _concat([(v, f), (bv, bf)])
    view = dict(eye=(1.6, 1.1, 2.0), target=(0.0, 0.35, 0.0), up=(0.0, 1.0, 0.0))
    return _make(v, f, "stadium", view=view, light=(2.0, 4.0, 3.0))


def soup(seed=0, n=10000, size=0.05):
    """n random triangles in the unit cube, corners within ``size`` of a random centre."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(size, 1.0 - size, size=(n, 1, 3))
    v = (c + rng.uniform(-size, size, size=(n, 3, 3))).reshape(-1, 3)
    return _make(v, np.arange(3 * n).reshape(n, 3), "soup")


def slivers(seed=0, n=2000, width=2e-3):
    """Hairball-like: n long thin triangles, each from one face of the unit cube to the opposite
    face (crossing every cell on its way), ``width`` wide at one end."""
    rng = np.random.default_rng(seed)
    axis = rng.integers(0, 3, size=n)
    p0 = rng.uniform(0, 1, size=(n, 3))
    p1 = rng.uniform(0, 1, size=(n, 3))
    p0[np.arange(n), axis] = 0.0
    p1[np.arange(n), axis] = 1.0
    side = rng.normal(size=(n, 3))
    d = p1 - p0
    side -= d * (np.sum(side * d, 1) / np.sum(d * d, 1))[:, None]
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    p2 = p1 - 0.02 * d + width * side
    v = np.stack([p0, p1, p2], 1).reshape(-1, 3)
    return _make(v, np.arange(3 * n).reshape(n, 3), "slivers")


def flat(seed=0, res=64, z=0.25, jitter=0.3):
    """All triangles in the plane z = ``z``: a res x res jittered grid over [0,1]^2 (shared vertices)."""
    rng = np.random.default_rng(seed)
    s = np.arange(res + 1) / res
    gx, gy = np.meshgrid(s, s, indexing="ij")
    j = rng.uniform(-jitter / res, jitter / res, size=(2, res + 1, res + 1))
    j[:, [0, -1], :] = 0.0
    j[:, :, [0, -1]] = 0.0
    gx, gy = gx + j[0], gy + j[1]
    v = np.stack([gx.reshape(-1), gy.reshape(-1), np.full(gx.size, z)], 1)
    i, k = np.meshgrid(np.arange(res), np.arange(res), indexing="ij")
    i, k = i.reshape(-1), k.reshape(-1)
    p = lambda a, b: a * (res + 1) + b  # noqa: E731
    f = np.concatenate([np.stack([p(i, k), p(i + 1, k), p(i + 1, k + 1)], 1),
                        np.stack([p(i, k), p(i + 1, k + 1), p(i, k + 1)], 1)])
    return _make(v, f, "flat", light=(0.3, 0.6, z + 1.0))


def room(seed=0, size=(10.0, 3.0, 8.0), n_boxes=6, n_spheres=4, sphere_subdivisions=3, wall_res=1.0,
         box_res=1):
    """Closed room (y up, floor y = 0, centred on x = z = 0) with boxes and spheres on the floor.
    wall_res: wall grid cells per unit length. Objects never overlap and are lifted off the floor
    by 1e-3 (no coplanar contact)."""
    rng = np.random.default_rng(seed)
    sx, sy, sz = size
    lo, hi = np.array([-sx / 2, 0.0, -sz / 2]), np.array([sx / 2, sy, sz / 2])
    res = [max(1, int(round(e * wall_res))) for e in size]
    parts = [box_mesh(lo, hi, res, inward=True)]
    placed = []  # (x, z, footprint radius)

    def place(r):
        for _ in range(200):
            x = rng.uniform(lo[0] + r + 0.2, hi[0] - r - 0.2)
            z = rng.uniform(lo[2] + r + 0.2, hi[2] - r - 0.2)
            if all((x - a) ** 2 + (z - b) ** 2 > (r + c + 0.1) ** 2 for a, b, c in placed):
                placed.append((x, z, r))
                return x, z
        return None

    gap = 1e-3
    for _ in range(n_boxes):
        w, d, h = rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.2), rng.uniform(0.3, min(1.5, 0.6 * sy))
        pos = place(0.5 * np.hypot(w, d))
        if pos is None:
            continue
        x, z = pos
        parts.append(box_mesh((x - w / 2, gap, z - d / 2), (x + w / 2, gap + h, z + d / 2), (box_res,) * 3))
    sv, sf = icosphere(sphere_subdivisions)
    for _ in range(n_spheres):
        r = rng.uniform(0.2, 0.6)
        pos = place(r)
        if pos is None:
            continue
        x, z = pos
        parts.append((sv * r + [x, gap + r, z], sf))
    v, f = _concat(parts)
    view = dict(eye=(lo[0] + 0.08 * sx, 0.55 * sy, 0.05 * sz), target=(hi[0], 0.3 * sy, 0.0), up=(0.0, 1.0, 0.0))
    return _make(v, f, "room", view=view, light=(0.1 * sx, 0.9 * sy, -0.1 * sz))


_BUILDERS = dict(sphere=sphere, stadium=stadium, soup=soup, slivers=slivers, flat=flat, room=room)


def make_scene(name, seed=0, **kw) -> Scene:
    """One of SCENE_NAMES, deterministic by seed; keyword arguments go to the builder."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown procedural scene {name!r}; known: {', '.join(SCENE_NAMES)}")
    s = _BUILDERS[name](seed=seed, **kw)
    s.name = name if not kw and not seed else f"{name}(seed={seed}{''.join(f', {k}={v}' for k, v in kw.items())})"
    return s


def default_scene() -> Scene:
    """The embedded scene of ``make demo``: the room with finer spheres and walls (~22K triangles)."""
    s = room(seed=0, n_boxes=8, n_spheres=4, sphere_subdivisions=4, wall_res=4.0, box_res=4)
    s.name = "room (default)"
    return s


def with_degenerates(scene: Scene, n=100, seed=0) -> Scene:
    """``scene`` plus n degenerate triangles: zero-area ones (a repeated vertex, or all three equal)
    and collinear ones (three distinct points on a segment), placed on existing vertices and edges
    (where a structure's tests are most likely to trip) and at random points of the box."""
    rng = np.random.default_rng(seed)
    v = scene.vertices.astype(np.float64)
    tri = scene.tri_vertices.astype(np.float64)
    lo, hi = scene.bounds
    new = np.empty((n, 3, 3))
    for k in range(n):
        kind = k % 4
        t = tri[rng.integers(len(tri))]
        a, b = t[0], t[1]
        if kind == 0:  # point triangle on a vertex
            new[k] = [a, a, a]
        elif kind == 1:  # repeated vertex: a segment along an existing edge
            new[k] = [a, b, b]
        elif kind == 2:  # (nearly: float32 rounding) collinear along an existing edge
            s = np.sort(rng.uniform(0, 1, 2))
            new[k] = [a, a + s[0] * (b - a), a + s[1] * (b - a)]
        else:  # exactly collinear (axis-aligned) at a random place in the box
            p = rng.uniform(lo, hi)
            d = np.zeros(3)
            d[rng.integers(3)] = 0.1 * scene.diagonal
            new[k] = [p, p + 0.3 * d, p + d]
    new = new.astype(np.float32).reshape(-1, 3)
    faces = np.concatenate([scene.faces, len(v) + np.arange(3 * n).reshape(n, 3)])
    s = Scene(np.vstack([scene.vertices, new]), faces, name=f"{scene.name}+{n}degenerate")
    s.view = getattr(scene, "view", None)
    s.light = getattr(scene, "light", None)
    return s
