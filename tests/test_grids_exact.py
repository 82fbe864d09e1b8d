"""The three grids' exact traversal (issue 9): a small dense object seen from far away, origins exactly
on the real cell planes (accel.planes()) with rays lying in them, interval ends at the hit, origins
far from the scene. Every grid and variant must give exactly what brute force with the same triangle
test gives (conftest.assert_finds_what_its_test_finds)."""

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from warp_accel.scenes.procedural import icosphere

from conftest import assert_finds_what_its_test_finds, build_cached, kind_variants, run_user_kernel

GRIDS = ["uniform_grid", "two_level_grid", "irregular_grid"]
GRID_VARIANTS = kind_variants(GRIDS)
GRID_DEFAULTS = [pytest.param(k, {}, id=k) for k in GRIDS]


@pytest.fixture(scope="module")
def tiny_sphere():
    v, f = icosphere(4)
    return wa.Scene((v * 1e-3).astype(np.float32), f.astype(np.int32), name="tiny_sphere4")


def far_view_rays(scene, n, distance, seed):
    """Origins `distance` away from random points inside random triangles, aimed at them."""
    rng = np.random.default_rng(seed)
    tv = scene.tri_vertices.astype(np.float64)
    pick = rng.integers(0, len(tv), n)
    w = rng.dirichlet([1.0, 1.0, 1.0], n)
    target = np.einsum("ij,ijk->ik", w, tv[pick])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = (target - distance * d).astype(np.float32)
    return o, (target - o.astype(np.float64)).astype(np.float32)


@pytest.mark.parametrize("kind,params", GRID_VARIANTS)
def test_small_object_from_far(kind, params, tiny_sphere):
    """icosphere(4) of radius 1e-3 from 1e3 to 1e6 of its sizes away (before the fix, hits were
    rejected in the cell where they lie and nearer hits in the next cell were missed)."""
    for distance, seed in ((1.0, 1), (10.0, 2), (100.0, 4), (1000.0, 3)):
        o, d = far_view_rays(tiny_sphere, 300, distance, seed)
        hits = assert_finds_what_its_test_finds(tiny_sphere, kind, params, o, d, label=f"distance {distance:g}")
        assert hits.hit.mean() > 0.9  # the rays do aim at the object


def plane_origin_rays(scene, planes, rng, n_per_plane=6):
    """Origins exactly on each declared plane (the other coordinates random in the scene box, a third
    of them on a plane of another axis too), half the directions lying in the plane (a zero component),
    two axis-parallel in-plane directions per plane."""
    lo, hi = scene.bounds
    os, ds = [], []
    for a in range(3):
        for x in planes[a]:
            o = rng.uniform(lo, hi, (n_per_plane, 3))
            o[:, a] = x
            b = (a + 1) % 3
            o[::3, b] = rng.choice(planes[b], len(o[::3]))
            d = rng.normal(size=(n_per_plane, 3))
            d[: n_per_plane // 2, a] = 0.0
            d[0] = 0.0
            d[0, b] = 1.0
            d[1] = 0.0
            d[1, (a + 2) % 3] = -1.0
            os.append(o)
            ds.append(d)
    return np.concatenate(os).astype(np.float32), np.concatenate(ds).astype(np.float32)


@pytest.mark.parametrize("kind,params", GRID_VARIANTS)
def test_origins_on_real_planes_in_plane_rays(kind, params, plane_scene):
    """Origins exactly on the cell planes the traversal computes (accel.planes()), rays lying in them,
    closest and any-hit; then interval ends at the hit: tmax = t, nextafter(t), tmin = nextafter(t),
    tmin == tmax."""
    rng = np.random.default_rng(23)
    accel = build_cached(plane_scene, kind, "cpu", **params)
    planes = accel.planes()
    assert all(len(p) > 1 for p in planes)
    o, d = plane_origin_rays(plane_scene, planes, rng)
    hits = assert_finds_what_its_test_finds(plane_scene, kind, params, o, d, label="on planes")
    assert hits.hit.mean() > 0.5
    m = hits.hit
    o, d, th = o[m], d[m], hits.t[m]
    up = np.nextafter(th, np.float32(np.inf))
    for label, t0, t1 in (("tmax=t", 0.0, th), ("tmax=next(t)", 0.0, up), ("tmin=next(t)", up, np.inf),
                          ("tmin=tmax", th, th)):
        h = assert_finds_what_its_test_finds(plane_scene, kind, params, o, d, t0, t1, label=label)
        lo_ = np.broadcast_to(np.float32(t0), th.shape)
        hi_ = np.broadcast_to(np.float32(t1), th.shape)
        assert np.all((h.t[h.hit] >= lo_[h.hit]) & (h.t[h.hit] < hi_[h.hit])), label
        if label == "tmin=tmax":
            assert not h.hit.any()


@pytest.mark.parametrize("kind,params", GRID_DEFAULTS)
def test_origins_far_from_the_scene(kind, params, plane_scene):
    """Origins 1e4 scene sizes away, aimed into the scene (grid entry cell from a far start point)."""
    o, d = far_view_rays(plane_scene, 400, 4e4, 5)
    assert_finds_what_its_test_finds(plane_scene, kind, params, o, d, label="1e4 sizes away")


# the in-kernel queries a user calls (each rescales the direction itself)
USER_QUERIES = {
    "uniform_grid": ("uniform_grid", "uniform_grid_closest_hit", "uniform_grid_any_hit"),
    "two_level_grid": ("two_level_grid", "two_level_grid_closest_hit", "two_level_grid_any_hit"),
    "irregular_grid": ("irregular_grid", "irregular_grid_closest_hit", "irregular_grid_any_hit"),
}


def named_queries(kind):
    """The kind's module-level closest/any-hit @wp.funcs (what a user imports)."""
    import importlib

    mod_name, closest_name, any_name = USER_QUERIES[kind]
    mod = importlib.import_module(f"warp_accel.kernels.{mod_name}")
    return getattr(mod, closest_name), getattr(mod, any_name)


@pytest.mark.parametrize("kind", GRIDS)
def test_user_kernel_any_direction_length(kind, plane_scene):
    """The in-kernel queries called from a user's kernel with unscaled directions of length 2^-100 ..
    2^100 (components down to ~1e-31, below geometry.TINY_DIR): the same hits as brute force through
    the trace kernel, t exactly scaled."""
    rng = np.random.default_rng(29)
    lo, hi = plane_scene.bounds
    o = rng.uniform(lo, hi, (500, 3)).astype(np.float32)
    d = rng.normal(size=(500, 3)).astype(np.float32)
    d[:100, 1] = 0.0
    ref = build_cached(plane_scene, "brute_force", "cpu").trace(o, d)
    acc = build_cached(plane_scene, kind, "cpu")
    for e in (-100, -40, 0, 40, 100):
        s = np.float32(2.0**e)
        t, p, a = run_user_kernel(acc, o, d * s, *named_queries(kind), tmax=1.0e38)
        hit = p >= 0
        assert np.array_equal(hit, ref.hit), e
        assert np.array_equal(a == 1, ref.hit), e
        np.testing.assert_array_equal(t[hit] * s, ref.t[hit])


# ---------------------------------------------------------------- sizes past int32 (issue 11)
def spanning_triangles(n=1000):
    """n triangles whose bounding boxes are each the whole scene box: every one touches every top cell,
    so a (triangle, cell) pair count is n x cells."""
    rng = np.random.default_rng(31)
    v = np.tile(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.0, 0.0, 1.0]]), (n, 1))
    v[1::3, 2] = rng.uniform(0.0, 0.5, n)  # not all the same triangle
    return wa.Scene(v.astype(np.float32), np.arange(3 * n).reshape(-1, 3))


@pytest.mark.parametrize("kind,params,name", [
    # 4096^3 cells: the cell count itself passes int32
    ("uniform_grid", {"density": 1e9}, "density"),
    # ~5e6 top cells x 1000 triangles = ~5e9 pairs: the int32 scan of the pair counts wraps to ~7e8
    ("two_level_grid", {"top_density": 5000.0}, "top_density"),
    ("irregular_grid", {"top_density": 5000.0}, "top_density"),
])
def test_sizes_past_int32_raise_before_allocating(kind, params, name):
    """With the memory budget out of the way, a total past int32 raises a clear error naming the
    parameter to lower, before anything is sized from it (a wrapped int32 total would size a small
    array that the next pass writes past). The error is a ValueError and a MemoryError, so it is
    caught like either kind's budget error."""
    from warp_accel.grid_common import GridSizeError

    with pytest.raises(GridSizeError, match=f"overflow the int32 indices.*lower {name}") as err:
        wa.build(spanning_triangles(), kind, max_memory_bytes=2**62, **params)
    assert isinstance(err.value, ValueError) and isinstance(err.value, MemoryError)


def test_checked_scan_totals_in_int64():
    """grid_common.checked_scan: a total that wraps int32 raises; one that fits comes back exactly
    (and the scan with it)."""
    from warp_accel.grid_common import GridSizeError, checked_scan

    big = wp.array(np.array([2**30, 2**30, 2**30, 0], np.int32), dtype=int)
    out = wp.empty(4, dtype=int)
    with pytest.raises(GridSizeError, match="lower x"):
        checked_scan(big, out, 3, 3 * 2**30, "test", "things", "x")
    ok = wp.array(np.array([2**29, 2**29, 2**29, 0], np.int32), dtype=int)
    assert checked_scan(ok, out, 3, 3 * 2**30, "test", "things", "x") == 3 * 2**29
    assert out.numpy().tolist() == [0, 2**29, 2**30, 3 * 2**29]
