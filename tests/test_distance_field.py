"""uniform_grid with distance_field=True (proximity clouds, Cohen & Sheffer 1994): the field against a
brute-force numpy Chebyshev distance transform (exact below its uint8 saturation, so a valid lower
bound), the traversal ray by ray against brute force on sparse scenes (an object in a large empty box,
the teapot in a stadium), on rays grazing the non-empty cells and on a shared real scene, fewer cells
visited than the plain walk, and the budget checked before the field is allocated."""

import os

import numpy as np
import pytest

import warp_accel as wa
from warp_accel import rays as R
from warp_accel.scenes.procedural import make_scene, sphere

from conftest import assert_finds_what_its_test_finds, build_cached, shared_scene_paths

KIND = "uniform_grid"
DF = {"distance_field": True}
CAP = 255


def object_in_empty_box(far=60.0):
    """A sphere at the origin and two tiny triangles at opposite far corners: a grid box ~100 times
    the object, empty but for the sphere's cells (no walls, unlike the stadium)."""
    s = sphere(seed=1, subdivisions=3)
    v = s.vertices.astype(np.float32)
    f = s.faces
    tiny = np.array([[0, 0, 0], [1e-2, 0, 0], [0, 1e-2, 0]], np.float32)
    extra = [tiny + far, tiny - far * np.float32(0.7)]
    verts = np.concatenate([v] + extra)
    faces = np.concatenate([f, len(v) + np.arange(3)[None], len(v) + 3 + np.arange(3)[None]])
    return wa.Scene(verts, faces)


def brute_clearance(ranges, res):
    """Chebyshev distance in cells from every cell to the nearest non-empty one (0 there), numpy, x fastest."""
    rx, ry, rz = (int(r) for r in res)
    occ = ranges[:, 0] != ranges[:, 1]
    z, y, x = np.meshgrid(np.arange(rz), np.arange(ry), np.arange(rx), indexing="ij")
    idx = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1).astype(np.int16)  # res <= 4096 here
    full = idx[occ]
    out = np.zeros(len(idx), np.int64)
    if len(full) == 0:
        out[:] = np.iinfo(np.int64).max
        return out
    for a in range(0, len(idx), 2048):
        q = idx[a:a + 2048]
        out[a:a + 2048] = np.abs(q[:, None, :] - full[None, :, :]).max(axis=2).min(axis=1)
    return out


def field_of(g):
    return g.handle.dist.numpy().astype(np.int64), g.handle.ranges.numpy(), np.array(g.stats["resolution"])


@pytest.fixture(scope="module")
def sparse():
    return object_in_empty_box()


@pytest.fixture(scope="module")
def stadium():
    return make_scene("stadium", subdivisions=3)


@pytest.mark.parametrize("which", ["sparse", "stadium", "soup"])
def test_field_is_the_exact_saturated_chebyshev_transform(which, request):
    scene = make_scene("soup", n=40, size=0.02) if which == "soup" else request.getfixturevalue(which)
    g = build_cached(scene, KIND, density=30.0 if which == "soup" else 3.0, **DF)
    dist, ranges, res = field_of(g)
    want = np.minimum(brute_clearance(ranges, res), CAP)
    assert (dist == 0).sum() == (ranges[:, 0] != ranges[:, 1]).sum()
    np.testing.assert_array_equal(dist, want)  # exact, hence a lower bound of the true clearance
    assert dist.max() >= 2, "no clearance worth a jump: the scene does not exercise the field"


def long_thin_scene():
    """Two tiny triangles 1000 apart along x: with a high density a grid of > 2 * 255 cells along x,
    nearly all of them empty (and few references)."""
    tri = np.array([[0, 0, 0], [0, 1e-3, 0], [0, 0, 1e-3]], np.float32)
    v = np.concatenate([tri, tri + np.float32([1000.0, 0, 0])])
    return wa.Scene(v, np.arange(6).reshape(2, 3))


def test_field_saturates_at_255_as_a_lower_bound():
    """The middle cells' true clearance exceeds the uint8 range and is stored as 255; rays along the
    grid still find both triangles."""
    scene = long_thin_scene()
    g = wa.build(scene, KIND, density=400.0, **DF)
    dist, ranges, res = field_of(g)
    assert res[0] > 2 * CAP + 2, res
    true = brute_clearance(ranges, res)
    assert true.max() > CAP
    np.testing.assert_array_equal(dist, np.minimum(true, CAP))
    o = np.float32([[500.0, 2e-4, 1e-4], [500.0, 2e-4, 1e-4]])
    d = np.float32([[1, 0, 0], [-1, 0, 0]])
    h = g.trace(o, d)
    assert h.hit.all() and h.capped == 0
    np.testing.assert_array_equal(h.t, wa.build(scene, "brute_force").trace(o, d).t)
    assert (h.visits < wa.build(scene, KIND, density=400.0).trace(o, d).visits / 4).all()


def random_rays(scene, n, seed):
    rng = np.random.default_rng(seed)
    lo, hi = scene.bounds
    c = 0.5 * (lo + hi)
    ext = float(np.max(hi - lo))
    o = (c + (rng.random((n, 3)) - 0.5) * 1.2 * ext).astype(np.float32)
    # half aimed at the triangles (the sparse object), half random
    tv = scene.tri_vertices
    tgt = tv[rng.integers(0, len(tv), n)].mean(axis=1)
    d = np.where(np.arange(n)[:, None] % 2 == 0, tgt - o, rng.normal(size=(n, 3)))
    return o, (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("which", ["sparse", "stadium"])
def test_rays_agree_with_brute_force_on_sparse_scenes(which, request):
    scene = request.getfixturevalue(which)
    o, d = random_rays(scene, 3000, seed=5)
    oc, dc = R.camera_rays(scene, 48, 32)
    # the jumps must pay: fewer cells visited than the plain walk on the same rays (the sparse box:
    # under half; the stadium's walls make every boundary cell non-empty, so its clearances are small)
    for label, (oo, dd) in (("random", (o, d)), ("camera", (oc, dc))):
        h = assert_finds_what_its_test_finds(scene, KIND, DF, oo, dd, label=f"{which} {label}")
        v_df, v_plain = h.visits.sum(), build_cached(scene, KIND).trace(oo, dd).visits.sum()
        assert v_df < (0.5 if which == "sparse" else 1.0) * v_plain, (label, v_df, v_plain)


def grazing_rays(g, scene, rng, per_cell=6, limit=400):
    """Rays through the empty space that end exactly on, or within an ulp of, the faces, edges and
    corners of non-empty cells (the planes as the traversal computes them), and rays aimed at triangle
    vertices and edge midpoints, all from random far points."""
    _, ranges, res = field_of(g)
    lo = np.array(g.stats["grid_lo"], np.float32)
    size = np.array(g.stats["cell_size"], np.float32)
    occ = np.flatnonzero(ranges[:, 0] != ranges[:, 1])
    occ = occ[rng.permutation(len(occ))[:limit]]
    cell = np.stack([occ % res[0], (occ // res[0]) % res[1], occ // (res[0] * res[1])], 1)
    pts = []
    for _ in range(per_cell):
        corner = cell + rng.integers(0, 2, cell.shape)  # a corner lattice point
        p = lo + corner.astype(np.float32) * size  # grid_plane's float32 rounding
        free = rng.random(cell.shape) < 0.4  # some coordinates free in the cell: faces and edges
        p = np.where(free, lo + (cell + rng.random(cell.shape)).astype(np.float32) * size, p).astype(np.float32)
        p = np.nextafter(p, p + rng.choice([-1.0, 0.0, 1.0], p.shape).astype(np.float32)).astype(np.float32)
        pts.append(p)
    tv = scene.tri_vertices.astype(np.float32)
    k = rng.integers(0, len(tv), limit)
    pts.append(tv[k, rng.integers(0, 3, limit)])
    pts.append(((tv[k, 0] + tv[k, 1]) * np.float32(0.5)).astype(np.float32))
    p = np.concatenate(pts)
    blo, bhi = scene.bounds
    c = 0.5 * (blo + bhi)
    ext = float(np.max(bhi - blo))
    dirs = rng.normal(size=p.shape)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    o = (p - dirs * ext * (0.3 + rng.random((len(p), 1)))).astype(np.float32)
    d = (p - o).astype(np.float32)
    # also axis-parallel rays along the lattice planes through the same points
    ax = rng.integers(0, 3, len(p))
    da = np.zeros_like(p)
    da[np.arange(len(p)), ax] = rng.choice([-1.0, 1.0], len(p))
    oa = p.copy()
    oa[np.arange(len(p)), ax] = (c[ax] - da[np.arange(len(p)), ax] * ext).astype(np.float32)
    return np.concatenate([o, oa]), np.concatenate([d, da]).astype(np.float32)


@pytest.mark.parametrize("which", ["sparse", "stadium"])
def test_rays_grazing_non_empty_cells(which, request):
    scene = request.getfixturevalue(which)
    g = build_cached(scene, KIND, **DF)
    o, d = grazing_rays(g, scene, np.random.default_rng(17))
    assert_finds_what_its_test_finds(scene, KIND, DF, o, d, label=which + " grazing")
    # with the interval ending right at the aimed points and beyond them (a jump past tmax or a hit)
    assert_finds_what_its_test_finds(scene, KIND, DF, o, d, tmax=1.0, any_hit=False, label=which + " tmax=1")


@pytest.mark.parametrize("name", ["cornell_box_original", "utah_teapot"])
def test_real_scenes_agree_with_brute_force(name):
    paths = [p for p in shared_scene_paths() if os.path.basename(p) == name + ".ply"]
    assert paths, f"{name}.ply missing from {wa.scenes_dir()}"
    scene = wa.load_scene(paths[0])
    o, d = R.camera_rays(scene, 48, 32, inside=name.startswith("cornell"))
    h = assert_finds_what_its_test_finds(scene, KIND, DF, o, d, label=name + " camera")
    do, dd, _ = R.diffuse_rays(scene, h, o, d, seed=2)
    assert_finds_what_its_test_finds(scene, KIND, DF, do, dd, label=name + " diffuse")


def test_stats_memory_and_budget(sparse):
    g = build_cached(sparse, KIND, **DF)
    plain = build_cached(sparse, KIND)
    assert g.stats["distance_field"] is True and plain.stats["distance_field"] is False
    assert g.stats["memory_bytes"] == plain.stats["memory_bytes"] + g.stats["cells"]  # one uint8 per cell
    assert {"field_table", "field"} <= set(g.stats["pass_seconds"])
    # a budget that holds the plain grid and its sort but not the field with its summed-area table
    # (many cells, few references): refused by the field's check, before the field is allocated
    scene = long_thin_scene()
    plain = wa.build(scene, KIND, density=400.0)
    cells, refs = plain.stats["cells"], plain.stats["references"]
    table = int(np.prod(np.array(plain.stats["resolution"]) + 1)) * 4
    need = plain.stats["memory_bytes"] + cells + table
    assert need - 1 >= plain.stats["memory_bytes"] + 4 * cells + 16 * refs  # the sort fits
    with pytest.raises(ValueError, match="max_memory_bytes") as e:
        wa.build(scene, KIND, density=400.0, max_memory_bytes=need - 1, **DF)
    assert "distance_field" in str(e.value)
    wa.build(scene, KIND, density=400.0, max_memory_bytes=need - 1)
    assert wa.build(scene, KIND, density=400.0, max_memory_bytes=need, **DF).stats["memory_bytes"] == (
        plain.stats["memory_bytes"] + cells)


def test_parameter_checked():
    s = make_scene("soup", n=20)
    with pytest.raises((TypeError, ValueError), match="distance_field"):
        wa.build(s, KIND, distance_field="yes")
