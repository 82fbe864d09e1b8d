"""Light buffer (warp_accel.light_buffer / kernels/light_buffer.py): the any-hit decision equals brute
force's (same triangle test) on every ray, whether the cell lists or the BVH fallback answered it;
the build is conservative (every sampled point of every triangle, seen from the light, lies in a
cell whose list holds the triangle, or the triangle is in the near list); parameters are checked
before any kernel runs; stats and memory are exact."""

import os

import numpy as np
import pytest

import warp_accel as wa
from warp_accel import rays as R
from warp_accel.light_buffer import LightBuffer
from warp_accel.params import BudgetError
from warp_accel.scenes.procedural import make_scene, with_degenerates

from conftest import build_cached

_scenes = {}


def hard_scene():
    """Triangles around a light at (0.3, 0.4, 0.2): one through the light (near list), one with a
    vertex 1e-4 from it, a floor that covers the whole -y face, walls that straddle cube faces and
    edges, one that passes behind the light's planes, slivers and tiny ones, plus degenerates."""
    L = np.array([0.3, 0.4, 0.2])
    tris = [
        [L + [-0.1, 0.0, -0.1], L + [0.1, 0.0, -0.1], L + [0.0, 0.0, 0.15]],  # contains the light
        [L + [1e-4, 0.0, 0.0], L + [0.3, 0.05, 0.0], L + [0.2, 0.3, 0.1]],  # a vertex next to it
        [L + [-5, -1, -5], L + [5, -1, -5], L + [0, -1, 5]],  # floor: the whole -y face and more
        [L + [-2, -2, 1], L + [2, -2, 1], L + [0, 3, 1]],  # +z wall straddling four faces
        [L + [1, -1, -1], L + [1, 1, -1], L + [1, 0, 2]],  # +x wall over a cube edge
        [L + [-1, -1, 1], L + [1, 1, -1], L + [-1, 1, 0.5]],  # passes on both sides of the light
        [L + [0.5, 0.5, 0.5], L + [0.5001, 0.5, 0.5], L + [0.5, 0.5, 0.50005]],  # tiny, on a cube diagonal
        [L + [-3, 0.2, -0.01], L + [3, 0.21, 0.01], L + [3, 0.2, 0.0]],  # a long sliver across faces
    ]
    rng = np.random.default_rng(2)
    c = L + rng.uniform(-1.5, 1.5, size=(300, 1, 3))
    soup = c + rng.uniform(-0.15, 0.15, size=(300, 3, 3))
    v = np.concatenate([np.asarray(tris, np.float64), soup]).reshape(-1, 3).astype(np.float32)
    sc = wa.Scene(v, np.arange(len(v), dtype=np.int32).reshape(-1, 3), name="light-hard")
    sc = with_degenerates(sc, n=40, seed=1)
    sc.light = L
    return sc


def scene(name):
    if name not in _scenes:
        if name == "room":
            _scenes[name] = with_degenerates(make_scene("room"), n=60, seed=3)
        elif name == "hard":
            _scenes[name] = hard_scene()
        else:
            path = os.path.join(wa.scenes_dir(), name + ".ply")
            assert os.path.isfile(path), f"shared scene {path} missing"
            _scenes[name] = wa.load_scene(path)
    return _scenes[name]


def ray_sets(sc, light, n=2000):
    """Ray sets (origins, directions, tmin, tmax): shadow rays from camera hits (compact), from
    random points to the light, rays not towards the light with finite and infinite tmax, and
    segments that end inside the near ball."""
    accel = build_cached(sc, "bvh", "cpu")
    o, d = R.camera_rays(sc, 48, 36, eye=light + np.array([0.01, 0.02, -0.03]), target=light + [1.0, -0.5, 0.3])
    h = accel.trace(o, d)
    so, sd, st, _ = R.shadow_rays(sc, h, o, d, light=light)
    out = [("camera-shadow", so, sd, 0.0, st)]
    ro, rd = R.random_rays(sc, n, seed=1)
    out.append(("random-to-light", ro, (light - ro).astype(np.float32), 0.0, np.float32(R.SHADOW_TMAX)))
    out.append(("random-finite", ro, rd, 0.0, np.float32(0.7 * sc.diagonal)))
    out.append(("random-infinite", ro[:300], rd[:300], 0.0, np.inf))
    out.append(("to-light-full", ro[:500], (light - ro[:500]).astype(np.float32), 0.0, np.float32(1.0)))
    out.append(("beyond-light", ro[:500], (light - ro[:500]).astype(np.float32), 0.5, np.float32(2.0)))
    return out


def check_exact(sc, lb, rays):
    bf = build_cached(sc, "brute_force", "cpu", triangle_test=lb.triangle_test)
    answered = 0
    for name, o, d, t0, t1 in rays:
        hl = lb.trace(o, d, tmin=t0, tmax=t1, any_hit=True)
        hb = bf.trace(o, d, tmin=t0, tmax=t1, any_hit=True)
        assert hl.capped == 0
        bad = np.flatnonzero((hl.prim >= 0) != (hb.prim >= 0))
        assert len(bad) == 0, f"{name}: {len(bad)} rays disagree with brute force, e.g. {bad[:5]}"
        # a reported occluder is hit by the ray's own test in [tmin, tmax)
        cmp = wa.compare(hl, hb, sc, o, d, t0, t1, any_hit=True)
        assert cmp.ours_wrong == 0, (name, cmp)
        answered += int((lb.segment_cells(o, d, t0, t1) >= 0).sum())
    return answered


@pytest.mark.parametrize("name,params", [
    ("hard", {}), ("hard", {"resolution": 1}), ("hard", {"resolution": 7}), ("hard", {"resolution": 64}),
    ("hard", {"triangle_test": "fast"}), ("hard", {"max_list": 0}), ("hard", {"max_list": 10**6}),
    ("room", {}), ("room", {"resolution": 3, "triangle_test": "fast"})],
    ids=["hard", "hard-R1", "hard-R7", "hard-R64", "hard-fast", "hard-nolists", "hard-unbounded", "room",
         "room-R3-fast"])
def test_exact_against_brute_force(name, params):
    sc = scene(name)
    params = dict(params)
    accel = build_cached(sc, "bvh", "cpu", triangle_test=params.pop("triangle_test", "watertight"))
    light = np.asarray(sc.light, np.float64)
    lb = LightBuffer(accel, light, **params)
    answered = check_exact(sc, lb, ray_sets(sc, light))
    assert answered > 0  # the lists answered some rays (not all fallbacks)
    if name == "hard":
        assert lb.stats["near_list"] >= 2  # the triangle through the light and the one next to it


def test_shared_interior():
    """dabrovic_sponza from inside, shadow rays to the default interior light: every ray exact."""
    sc = scene("dabrovic_sponza")
    accel = build_cached(sc, "bvh", "cpu")
    light = R.default_light(sc, inside=True)
    lb = LightBuffer(accel, light)
    o, d = R.camera_rays(sc, 32, 24, inside=True)
    h = accel.trace(o, d)
    so, sd, st, _ = R.shadow_rays(sc, h, o, d, light=light)
    assert check_exact(sc, lb, [("shadow", so, sd, 0.0, st)]) > 0.5 * len(so)


def _cell_keys(w, res):
    """numpy float64 version of the query's cell decision (direction_cell); -1 near borders."""
    a = np.abs(w)
    k = np.argmax(a, axis=1)
    kk = np.arange(len(w))
    z = a[kk, k]
    face = 2 * k + (w[kk, k] < 0)
    u = w[kk, (k + 1) % 3] / np.where(z > 0, z, 1.0)
    v = w[kk, (k + 2) % 3] / np.where(z > 0, z, 1.0)
    fu, fv = (u + 1) * 0.5 * res, (v + 1) * 0.5 * res
    au, av = np.floor(fu), np.floor(fv)
    eps = 1e-6 * res
    ok = (z > 0) & (np.abs(u) < 1 - 1e-6) & (np.abs(v) < 1 - 1e-6)
    ok &= (fu - au > eps) & (au + 1 - fu > eps) & (fv - av > eps) & (av + 1 - fv > eps)
    return np.where(ok, (face * res + au.astype(np.int64)) * res + av.astype(np.int64), -1)


@pytest.mark.parametrize("resolution", [None, 5])
def test_lists_are_conservative(resolution):
    """Points sampled on every triangle (vertices, edge points, interior), seen from the light, fall
    in cells whose lists hold that triangle (or it is in the near list)."""
    sc = scene("hard")
    accel = build_cached(sc, "bvh", "cpu")
    lb = LightBuffer(accel, sc.light, resolution=resolution)
    r = lb.stats["resolution"]
    starts = lb.arrays["cell_start"].numpy()
    slots = lb.arrays["slots"].numpy()
    prim_of_slot = accel.arrays["prim_idx"].numpy()
    ncells = 6 * r * r
    near = set(prim_of_slot[slots[starts[ncells]:starts[ncells + 1]]].tolist())
    lists = {}
    for c in range(ncells):
        for p in prim_of_slot[slots[starts[c]:starts[c + 1]]]:
            lists.setdefault(int(p), set()).add(c)
    rng = np.random.default_rng(0)
    tv = sc.tri_vertices.astype(np.float64)
    b = rng.dirichlet([0.3, 0.3, 0.3], size=(len(tv), 40))
    b[:, :3] = np.eye(3)
    b[:, 3:6] = [[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]]
    pts = np.einsum("tsk,tkj->tsj", b, tv)
    checked = 0
    for t in range(len(tv)):
        if t in near:
            continue
        keys = _cell_keys(pts[t] - np.asarray(sc.light, np.float64), r)
        keys = keys[keys >= 0]
        missing = set(keys.tolist()) - lists.get(t, set())
        assert not missing, f"triangle {t}: points in cells {sorted(missing)[:5]} that do not list it"
        checked += len(keys)
    assert checked > 0
    # stats: exact memory, the lists' layout
    assert lb.memory_bytes() == sum(a.size * 4 for a in lb.arrays.values())
    assert starts[0] == 0 and starts[-1] == lb.stats["references"] == len(slots) and np.all(np.diff(starts) >= 0)


def test_parameters_and_budget():
    sc = scene("room")
    accel = build_cached(sc, "bvh", "cpu")
    lb = LightBuffer(accel, sc.light)
    n = sc.num_triangles
    assert lb.stats["resolution"] == max(1, round((n / 6) ** 0.5))
    assert LightBuffer(accel, sc.light, cells_per_triangle=4.0).stats["resolution"] == round((4 * n / 6) ** 0.5)
    assert lb.stats["max_list"] >= 1 and set(lb.stats["pass_seconds"]) >= {"count", "scan", "emit", "sort"}
    with pytest.raises(ValueError, match="resolution"):
        LightBuffer(accel, sc.light, resolution=0)
    with pytest.raises(TypeError, match="resolution"):
        LightBuffer(accel, sc.light, resolution=2.5)
    with pytest.raises(ValueError, match="cells_per_triangle"):
        LightBuffer(accel, sc.light, cells_per_triangle=-1.0)
    with pytest.raises(TypeError, match="unknown parameters"):
        LightBuffer(accel, sc.light, resolutoin=4)
    with pytest.raises(BudgetError, match="max_memory_bytes"):
        LightBuffer(accel, sc.light, resolution=2048, max_memory_bytes=2**20)  # before any kernel
    with pytest.raises(BudgetError, match="references"):
        LightBuffer(accel, sc.light, resolution=512, max_memory_bytes=8 * 2**20)  # after the count pass
    with pytest.raises(ValueError, match="light"):
        LightBuffer(accel, [0.0, np.nan, 0.0])
    with pytest.raises(TypeError, match="'bvh'"):
        LightBuffer(build_cached(sc, "uniform_grid", "cpu"), sc.light)
    with pytest.raises(NotImplementedError):
        lb.update(sc.vertices)
    # closest hits are the BVH's
    o, d = R.camera_rays(sc, 16, 12)
    assert np.array_equal(lb.trace(o, d).t, accel.trace(o, d).t)
