"""Hard cases for every registered kind, each judged ray by ray by the float64 oracle.

For structures: 0 oracle-confirmed errors. For the reference warp_mesh: the brute-force oracle
kind is never wrong where the two disagree; warp_mesh's own confirmed errors are reported."""

import numpy as np
import pytest

import warp_accel as wa
from warp_accel.scenes.procedural import make_scene, with_degenerates

from conftest import ALL_KINDS, box_points, check_against, every_origin_every_dir, random_dirs, signed_zero_dirs

RNG_SEED = 7


def assert_clean(cmp, kind, record_property=None):
    assert cmp.ref_wrong == 0, f"oracle kind wrong on rays {cmp.ref_wrong_rays[:10]}: {cmp}"
    if kind == "warp_mesh":
        if record_property is not None:
            record_property("warp_mesh_confirmed_errors", cmp.ours_wrong)
        if cmp.ours_wrong:
            print(f"warp_mesh confirmed errors: {cmp.ours_wrong} rays {cmp.ours_wrong_rays[:10]}")
        return
    assert cmp.ours_wrong == 0, f"{kind}: oracle-confirmed errors on rays {cmp.ours_wrong_rays[:10]}: {cmp}"


@pytest.fixture(scope="module")
def sphere():
    return make_scene("sphere", seed=0)


@pytest.fixture(scope="module")
def soup():
    return make_scene("soup", seed=1, n=2000)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_closed_sphere_edges_and_vertices_from_inside(kind, sphere, record_property):
    """Rays from inside through every vertex and every edge midpoint of a closed mesh: no escapes."""
    v = sphere.vertices.astype(np.float64)
    f = sphere.faces
    center = v.mean(axis=0)
    targets = [v, 0.5 * (v[f[:, 0]] + v[f[:, 1]]), 0.5 * (v[f[:, 1]] + v[f[:, 2]]), (v[f].mean(axis=1))]
    targets = np.concatenate(targets)
    rng = np.random.default_rng(RNG_SEED)
    origins = np.concatenate([np.repeat(center[None], len(targets), 0),
                              center + (rng.random((len(targets), 3)) - 0.5) * 0.2]).astype(np.float32)
    dirs = (np.concatenate([targets, targets]) - origins).astype(np.float32)
    cmp, hits = check_against(sphere, kind, origins, dirs)
    assert_clean(cmp, kind, record_property)
    escapes = int((hits.prim == -1).sum())
    if kind != "warp_mesh":
        assert escapes == 0, f"{kind}: {escapes} rays escaped a closed mesh"
    else:
        record_property("warp_mesh_escapes", escapes)
    # any-hit must agree: every ray is occluded
    cmp_any, hits_any = check_against(sphere, kind, origins, dirs, any_hit=True)
    assert_clean(cmp_any, kind)
    if kind != "warp_mesh":
        assert int((hits_any.prim == -1).sum()) == 0


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_axis_parallel_signed_zero(kind, soup):
    rng = np.random.default_rng(RNG_SEED)
    dirs = signed_zero_dirs()
    assert np.signbit(dirs).sum() > 6  # -0.0 really present
    o, d = every_origin_every_dir(box_points(soup, rng, 300, grow=0.1), dirs)
    cmp, _ = check_against(soup, kind, o, d)
    assert_clean(cmp, kind)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_origins_on_lattice_planes_and_scene_box(kind, soup):
    """Origins snapped to dyadic fractions of the box (the cell planes of grids of many
    resolutions) and onto the box faces; axis-parallel, diagonal and random directions."""
    rng = np.random.default_rng(RNG_SEED)
    lo, hi = soup.bounds
    ext = hi - lo
    n = 600
    frac = rng.integers(0, 33, size=(n, 3)) / 32.0
    o = (lo + frac * ext).astype(np.float32)
    face = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    o2 = box_points(soup, rng, n)
    o2[np.arange(n), face] = np.where(side == 1, hi[face], lo[face])
    dirs = np.concatenate([random_dirs(rng, n),
                           np.sign(rng.normal(size=(n, 3))).astype(np.float32),
                           random_dirs(rng, n)])
    origins = np.concatenate([o, o, o2])
    cmp, _ = check_against(soup, kind, origins, dirs)
    assert_clean(cmp, kind)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_triangles_in_lattice_planes(kind):
    """Axis-aligned quads lying exactly in dyadic planes of the box, hit head-on and grazing."""
    quads = []
    for k in range(9):
        z = k / 8.0
        for (a, b) in ((0, 1), (1, 2), (0, 2)):
            c = 3 - a - b
            base = np.zeros((4, 3))
            base[:, c] = z
            base[[1, 2], a] = 1.0
            base[[2, 3], b] = 1.0
            quads.append(base)
    v = np.concatenate(quads).astype(np.float32)
    f = np.concatenate([[[4 * i, 4 * i + 1, 4 * i + 2], [4 * i, 4 * i + 2, 4 * i + 3]] for i in range(len(quads))])
    scene = wa.Scene(v, f, name="lattice_quads")
    rng = np.random.default_rng(RNG_SEED)
    n = 1500
    o = (rng.integers(0, 17, (n, 3)) / 16.0 + rng.normal(scale=0.01, size=(n, 3))).astype(np.float32)
    d = np.concatenate([random_dirs(rng, n // 2), np.eye(3, dtype=np.float32)[rng.integers(0, 3, n - n // 2)]])
    cmp, _ = check_against(scene, kind, o, d)
    assert_clean(cmp, kind)


@pytest.mark.parametrize("kind", ALL_KINDS)
@pytest.mark.parametrize("name", ["flat", "stadium", "slivers", "room"])
def test_procedural_scenes(kind, name):
    scene = make_scene(name, seed=3)
    rng = np.random.default_rng(RNG_SEED)
    lo, hi = scene.bounds
    center = 0.5 * (lo + hi)
    n = 1500
    o = np.concatenate([box_points(scene, rng, n, grow=0.05),
                        np.repeat(center[None], n, 0) + rng.normal(scale=1e-3, size=(n, 3)) * (hi - lo)])
    o = o.astype(np.float32)
    d = random_dirs(rng, 2 * n)
    if name == "flat":
        d[:n, 2] = np.where(np.abs(d[:n, 2]) < 0.05, 0.3, d[:n, 2])  # many rays crossing the plane
    cmp, _ = check_against(scene, kind, o, d)
    assert_clean(cmp, kind)
    cmp, _ = check_against(scene, kind, o, d, any_hit=True)
    assert_clean(cmp, kind)


@pytest.mark.parametrize("kind", ALL_KINDS)
@pytest.mark.parametrize("scale,offset", [(1.0, 1e5), (1e-3, 0.0), (1e-3, 1e2)])
def test_translated_and_scaled(kind, soup, scale, offset):
    scene = soup.transformed(scale=scale, offset=(offset, -offset, 0.5 * offset))
    rng = np.random.default_rng(RNG_SEED)
    o = box_points(scene, rng, 2000, grow=0.1)
    d = random_dirs(rng, 2000)
    cmp, _ = check_against(scene, kind, o, d)
    assert_clean(cmp, kind)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_degenerate_triangles_mixed_in(kind, soup):
    scene = with_degenerates(soup, 300, seed=2)
    rng = np.random.default_rng(RNG_SEED)
    o = box_points(scene, rng, 2000, grow=0.1)
    # half the rays aimed at vertices, where zero-area triangles sit
    targets = scene.vertices[rng.integers(0, len(scene.vertices), 1000)]
    d = np.concatenate([random_dirs(rng, 1000), targets - o[1000:]]).astype(np.float32)
    cmp, _ = check_against(scene, kind, o, d)
    assert_clean(cmp, kind)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_interval_limits(kind, soup):
    """tmin > 0, tiny tmax, tmax = inf, per-ray intervals; rays starting inside the scene."""
    rng = np.random.default_rng(RNG_SEED)
    n = 2000
    o = box_points(soup, rng, n)
    d = random_dirs(rng, n) * rng.uniform(0.1, 10.0, (n, 1)).astype(np.float32)  # unnormalised
    diag = soup.diagonal
    scale = np.linalg.norm(d, axis=1)
    cases = [
        (0.0, np.inf),
        (0.25 * diag / scale, np.inf),
        (0.0, 1e-3 * diag / scale),
        (0.1 * diag / scale, 0.3 * diag / scale),
        (rng.uniform(0, 0.2, n) * diag / scale, rng.uniform(0.2, 1.0, n) * diag / scale),
    ]
    for tmin, tmax in cases:
        tmin = np.broadcast_to(np.asarray(tmin, np.float32), (n,)).copy()
        tmax = np.broadcast_to(np.asarray(tmax, np.float32), (n,)).copy()
        for any_hit in (False, True):
            cmp, hits = check_against(soup, kind, o, d, tmin, tmax, any_hit=any_hit)
            assert_clean(cmp, kind)
            h = hits.prim != -1
            if kind != "warp_mesh" or not any_hit:
                assert np.all(hits.t[h] >= tmin[h]) and np.all(hits.t[h] < tmax[h])


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_nan_and_degenerate_rays_are_defined_misses(kind, soup):
    accel = wa.build(soup, kind)
    o = np.array([[np.nan, 0, 0], [0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [np.inf, 0, 0], [0.5, 0.5, 0.5]], np.float32)
    d = np.array([[1, 0, 0], [np.nan, 1, 0], [0, 0, 0], [1, 0, 0], [np.inf, 0, 0]], np.float32)
    for any_hit in (False, True):
        hits = accel.trace(o, d, validate=False, any_hit=any_hit)
        assert np.all(hits.prim == -1) and np.all(np.isinf(hits.t))
    with pytest.raises(ValueError):
        accel.trace(o, d)
