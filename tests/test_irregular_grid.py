"""Irregular grid: invariants after every pass (build, merge, flatten, each expansion pass) on small
scenes, and ray-by-ray agreement with brute_force (adjudicated by the float64 oracle)."""

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from warp_accel.scenes.procedural import make_scene
from warp_accel import rays as R
from warp_accel.kernels.irregular_grid import IrregularGrid, irregular_grid_any_hit, irregular_grid_closest_hit

KIND = "irregular_grid"


# ------------------------------------------------------------------------------------------ helpers


def build(scene, **kw):
    return wa.build(scene, KIND, keep_stages=True, **kw)


def sat_overlap(tri, bmin, bmax):
    """Closed triangle/box overlap (separating axis theorem) in float64, vectorised over pairs."""
    c = 0.5 * (bmin + bmax)
    h = 0.5 * (bmax - bmin)
    v = tri - c[:, None, :]
    ok = np.all((v.min(axis=1) <= h) & (v.max(axis=1) >= -h), axis=1)
    e = [v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]]
    axes = [np.cross(e[0], e[1])]
    for ed in e:
        for k in range(3):
            u = np.zeros_like(ed)
            u[:, k] = 1.0
            axes.append(np.cross(u, ed))
    for a in axes:
        p = np.einsum("pvk,pk->pv", v, a)
        r = np.sum(h * np.abs(a), axis=1)
        ok &= ~((p.min(axis=1) > r) | (p.max(axis=1) < -r))
    return ok


def cell_refs(stage):
    lo, hi, refs = stage["cell_lo"], stage["cell_hi"], stage["refs"]
    return [refs[lo[c, 3]:hi[c, 3]] for c in range(len(lo))]


def assert_ascending(stage):
    for r in cell_refs(stage):
        assert np.all(np.diff(r) > 0), "refs not strictly ascending within a cell"


def assert_refs_complete(acc, stage):
    """Every triangle that overlaps a cell's box (shrunk by 1e-6 voxel, so touching is not flagged)
    is in the cell's list."""
    lo, hi = stage["cell_lo"], stage["cell_hi"]
    bl, bh = acc.cell_world_boxes(lo, hi)
    h = np.array(acc.info.h, dtype=np.float64)
    bl = bl.astype(np.float64) + 1e-6 * h
    bh = bh.astype(np.float64) - 1e-6 * h
    tri = acc.scene.tri_vertices.astype(np.float64)
    tl, th = tri.min(axis=1), tri.max(axis=1)
    refs = cell_refs(stage)
    for c0 in range(0, len(lo), 256):
        cs = np.arange(c0, min(c0 + 256, len(lo)))
        cand = np.all((tl[None] <= bh[cs, None]) & (th[None] >= bl[cs, None]), axis=2)
        ci, pi = np.nonzero(cand)
        if len(ci) == 0:
            continue
        cells = cs[ci]
        hit = sat_overlap(tri[pi], bl[cells], bh[cells])
        for c, p in zip(cells[hit], pi[hit]):
            assert np.searchsorted(refs[c], p) < len(refs[c]) and refs[c][np.searchsorted(refs[c], p)] == p, \
                f"triangle {p} overlaps cell {c} {lo[c, :3]}..{hi[c, :3]} but is not referenced"


def all_voxels(acc):
    v = acc.stats["virtual_resolution"]
    g = np.stack(np.meshgrid(np.arange(v[0]), np.arange(v[1]), np.arange(v[2]), indexing="ij"), -1)
    return g.reshape(-1, 3).astype(np.int32)


def assert_tiles(acc, stage):
    """Before expansion: the voxel map sends every voxel to a cell containing it, each cell owns
    exactly its box, and the boxes tile the virtual grid."""
    lo, hi = stage["cell_lo"][:, :3], stage["cell_hi"][:, :3]
    vox = all_voxels(acc)
    owner = acc.lookup_voxels(vox, stage["voxel_map"])
    assert owner.min() >= 0 and owner.max() < len(lo)
    assert np.all((vox >= lo[owner]) & (vox < hi[owner])), "voxel map sends a voxel to a cell not containing it"
    vol = np.prod((hi - lo).astype(np.int64), axis=1)
    assert vol.sum() == len(vox), "cell volumes do not add up to the virtual grid"
    assert np.array_equal(np.bincount(owner, minlength=len(lo)), vol), "owned region != cell box"
    return owner


def sah_cost(acc, stage):
    h = np.array(acc.info.h, dtype=np.float64)
    e = (stage["cell_hi"][:, :3] - stage["cell_lo"][:, :3]) * h
    a = e[:, 0] * e[:, 1] + e[:, 1] * e[:, 2] + e[:, 2] * e[:, 0]
    n = stage["cell_hi"][:, 3] - stage["cell_lo"][:, 3]
    return float(np.sum(a * (n + 1)))


# ------------------------------------------------------------------------------------------ scenes


@pytest.fixture(scope="module")
def scenes():
    return {
        "sphere": make_scene("sphere", subdivisions=2),
        "soup": make_scene("soup", seed=2, n=400, size=0.1),
        "slivers": make_scene("slivers", seed=1, n=150),
        "flat": make_scene("flat", res=8),
        "room": make_scene("room", seed=0, n_boxes=2, n_spheres=1, sphere_subdivisions=2),
    }


SMALL = ["sphere", "soup", "slivers", "flat", "room"]


# ------------------------------------------------------------------------------------------ invariants


@pytest.mark.parametrize("name", SMALL)
def test_invariants_every_pass(scenes, name):
    sc = scenes[name]
    acc = build(sc, expansion_passes=2)
    st = acc.stages
    # the stored shift is the depth used for coordinates (App. A.3)
    assert acc.stats["virtual_resolution"] == tuple(d << acc.stats["shift"] for d in acc.stats["top_dims"])
    for key in st:
        assert_ascending(st[key])
        assert_refs_complete(acc, st[key])
    # before expansion: tiling and voxel-map consistency, before and after flattening
    own_build = assert_tiles(acc, st["build"])
    own_merge = assert_tiles(acc, st["merge"])
    own_flat = assert_tiles(acc, st["flatten"])
    assert np.array_equal(own_merge, own_flat), "flattening changed a voxel's owner"
    assert np.array_equal(st["merge"]["cell_lo"], st["flatten"]["cell_lo"])
    # merged cells reference exactly the union of the initial cells they cover
    ref0 = cell_refs(st["build"])
    refm = cell_refs(st["merge"])
    union = [set() for _ in refm]
    for c0, r in enumerate(ref0):
        v = st["build"]["cell_lo"][c0, :3]
        vid = (v[0] * acc.stats["virtual_resolution"][1] + v[1]) * acc.stats["virtual_resolution"][2] + v[2]
        union[own_merge[vid]].update(r.tolist())
    for c, r in enumerate(refm):
        assert set(r.tolist()) == union[c]
    # merging never increases the total SAH cost, pass by pass
    costs = [sah_cost(acc, st["build"])] + [sah_cost(acc, st[k]) for k in st if k.startswith("merge_pass")]
    assert all(b <= a * (1 + 1e-6) for a, b in zip(costs, costs[1:])), costs
    # expansion: boxes only grow, stay inside the virtual grid, refs never change
    v = np.array(acc.stats["virtual_resolution"])
    own_lo, own_hi = st["flatten"]["cell_lo"], st["flatten"]["cell_hi"]
    for key in ("expand_0", "expand_1"):
        lo, hi = st[key]["cell_lo"], st[key]["cell_hi"]
        assert np.all(lo[:, :3] <= own_lo[:, :3]) and np.all(hi[:, :3] >= own_hi[:, :3])
        assert np.all(lo[:, :3] >= 0) and np.all(hi[:, :3] <= v)
        assert np.array_equal(lo[:, 3], own_lo[:, 3]) and np.array_equal(hi[:, 3], own_hi[:, 3])
        assert np.array_equal(st[key]["refs"], st["flatten"]["refs"])
    if acc.stats["compressed"]:  # the 16-byte encoding decodes to the final cells
        w = acc.arrays["cells"].numpy().astype(np.int64)
        fin = st["expand_1"]
        lo = np.stack([w[:-1, 0] & 0xFFFF, (w[:-1, 0] >> 16) & 0xFFFF, w[:-1, 1] & 0xFFFF], 1)
        hi = np.stack([(w[:-1, 1] >> 16) & 0xFFFF, w[:-1, 2] & 0xFFFF, (w[:-1, 2] >> 16) & 0xFFFF], 1)
        assert np.array_equal(lo, fin["cell_lo"][:, :3]) and np.array_equal(hi, fin["cell_hi"][:, :3])
        assert np.array_equal(w[:-1, 3], fin["cell_lo"][:, 3]) and np.array_equal(w[1:, 3], fin["cell_hi"][:, 3])
    grown = np.sum(st["expand_1"]["cell_hi"][:, :3] - st["expand_1"]["cell_lo"][:, :3]) - \
        np.sum(own_hi[:, :3] - own_lo[:, :3])
    assert grown > 0, "expansion never grew a box"


def test_precise_expansion_invariants(scenes):
    for name in ("soup", "room"):
        acc = build(scenes[name], expansion_subset_only=False, expansion_passes=2)
        for key in ("expand_0", "expand_1"):
            assert_refs_complete(acc, acc.stages[key])
        vol = lambda s: np.sum(np.prod((s["cell_hi"][:, :3] - s["cell_lo"][:, :3]).astype(np.int64), axis=1))
        assert vol(acc.stages["expand_1"]) > vol(acc.stages["flatten"]), "precise expansion never grew a box"


def test_alpha_zero_is_unmerged(scenes):
    acc = build(scenes["soup"], merge_alpha=0.0)
    for k in ("cell_lo", "cell_hi", "refs", "voxel_map"):
        assert np.array_equal(acc.stages["build"][k], acc.stages["merge"][k])
    assert acc.stats["cells"] == acc.stats["cells_initial"]
    merged = build(scenes["soup"])
    assert merged.stats["cells"] < merged.stats["cells_initial"]


def test_merge_memo_same_result(scenes):
    """Remembering rejected pairs only saves work: the merged grid is the same as re-evaluating all."""
    for name in ("soup", "room", "slivers"):
        a = build(scenes[name])
        b = build(scenes[name], merge_memo=False)
        assert a.stats["merge_passes_cells"] == b.stats["merge_passes_cells"]
        for k in ("cell_lo", "cell_hi", "refs", "voxel_map"):
            assert np.array_equal(a.stages["merge"][k], b.stages["merge"][k]), k


def test_expansion_memo_same_result(scenes):
    """Skipping faces found blocked (subset rule) only saves work: every expansion pass is the same."""
    for name in ("soup", "room", "slivers", "flat"):
        a = build(scenes[name])
        b = build(scenes[name], expansion_memo=False)
        for k in a.arrays:
            assert np.array_equal(a.arrays[k].numpy(), b.arrays[k].numpy()), (name, k)
        for st in (s for s in a.stages if s.startswith("expand")):
            for k in ("cell_lo", "cell_hi"):
                assert np.array_equal(a.stages[st][k], b.stages[st][k]), (name, st, k)


@pytest.mark.parametrize("name", ["soup", "room", "slivers"])
def test_concat_matches_reference_sort(scenes, name):
    """The counting sort of the concatenation equals a stable sort by cell of the levels' kept refs
    (the reference the radix-sort version computed), ranges included."""
    acc = build(scenes[name])
    ci = acc.concat_input
    keys = ci["cid"][ci["word"]]
    order = np.argsort(keys, kind="stable")
    st = acc.stages["build"]
    n = len(st["cell_lo"])
    assert np.array_equal(st["refs"][: len(order)], ci["prim"][order])
    first = np.concatenate([[0], np.cumsum(np.bincount(keys, minlength=n))])
    assert np.array_equal(st["cell_lo"][:, 3], first[:-1]) and np.array_equal(st["cell_hi"][:, 3], first[1:])


def test_builds_identical(scenes):
    for name in ("soup", "room"):
        a = build(scenes[name])
        b = build(scenes[name])
        assert sorted(a.arrays) == sorted(b.arrays)
        for k in a.arrays:
            assert np.array_equal(a.arrays[k].numpy(), b.arrays[k].numpy()), k
        for k in a.stages:
            for name in a.stages[k]:
                assert np.array_equal(a.stages[k][name], b.stages[k][name]), (k, name)


def test_flat_scene_guard(scenes):
    acc = build(scenes["flat"])
    dims = acc.stats["top_dims"]
    assert all(d >= 2 and d % 2 == 0 for d in dims)
    assert np.all(np.isfinite(np.array(acc.info.g))) and min(acc.info.h) > 0
    assert acc.stats["cells"] < 50 * scenes["flat"].num_triangles


@pytest.mark.parametrize("ntri", [1, 3])
def test_tiny_scenes(ntri):
    rng = np.random.default_rng(ntri)
    v = rng.random((3 * ntri, 3)).astype(np.float32)
    sc = wa.Scene(v, np.arange(3 * ntri).reshape(-1, 3))
    acc = build(sc)
    for key in ("build", "merge", "flatten"):
        assert_tiles(acc, acc.stages[key])
        assert_refs_complete(acc, acc.stages[key])
    c = v.reshape(-1, 3, 3).mean(axis=1)
    o = (rng.random((400, 3)) * 3 - 1).astype(np.float32)
    d = (c[rng.integers(0, ntri, 400)] - o).astype(np.float32)
    h = acc.trace(o, d)
    r = wa.build(sc, "brute_force").trace(o, d)
    assert wa.compare(h, r, sc, o, d).ours_wrong == 0
    assert (h.prim >= 0).sum() > 300


def test_params():
    sc = make_scene("sphere", subdivisions=1)
    with pytest.raises(TypeError):
        wa.build(sc, KIND, not_a_param=1)
    with pytest.raises(ValueError):
        wa.build(sc, KIND, top_density=-1.0)
    with pytest.raises(ValueError):
        wa.build(sc, KIND, merge_alpha=1.5)
    with pytest.raises(ValueError):
        wa.build(sc, KIND, preset="nope")
    with pytest.raises(MemoryError):
        wa.build(sc, KIND, max_memory_bytes=1000)
    paper = wa.build(sc, KIND, preset="paper")
    assert paper.stats["top_density"] == 0.15 and paper.stats["second_density"] == 3.0
    acc = wa.build(sc, KIND)
    for k in ("scene_box", "top_refs", "octree_levels", "concatenate", "merge", "flatten", "expand"):
        assert k in acc.stats["pass_seconds"]
    for k in ("cells", "refs", "map_words", "shift", "virtual_resolution"):
        assert k in acc.stats


# ------------------------------------------------------------------------------------------ rays


def random_rays(scene, n, seed):
    rng = np.random.default_rng(seed)
    lo, hi = scene.bounds
    ext = hi - lo
    o = (lo - 0.2 * ext + rng.random((n, 3)) * ext * 1.4).astype(np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    return o, d


VARIANTS = [dict(), dict(expansion_subset_only=False), dict(expansion_passes=0), dict(expansion_passes=1),
            dict(merge_alpha=0.0), dict(flatten=False), dict(flatten_span=1), dict(compress=False),
            dict(triangle_test="fast")]


CASES = [(n, p) for n in ("sphere", "soup", "room") for p in VARIANTS] + \
    [(n, p) for n in ("slivers", "flat") for p in (dict(), dict(expansion_subset_only=False))]


@pytest.mark.parametrize("name,params", CASES,
                         ids=[f"{n}-" + (",".join(f"{k}={v}" for k, v in p.items()) or "default") for n, p in CASES])
def test_agrees_with_brute_force(scenes, name, params):
    sc = scenes[name]
    acc = wa.build(sc, KIND, **params)
    bf = wa.build(sc, "brute_force", triangle_test=params.get("triangle_test", "watertight"))
    o, d = random_rays(sc, 1500, 3)
    co, cd = R.camera_rays(sc, 40, 30)
    o, d = np.concatenate([o, co]), np.concatenate([d, cd])
    for any_hit in (False, True):
        for tmin, tmax in ((0.0, np.inf), (0.05 * sc.diagonal, 0.5 * sc.diagonal)):
            h = acc.trace(o, d, tmin, tmax, any_hit=any_hit)
            r = bf.trace(o, d, tmin, tmax, any_hit=any_hit)
            cmp = wa.compare(h, r, sc, o, d, tmin, tmax, any_hit=any_hit)
            if params.get("triangle_test") == "fast":
                # the fast test may leak through shared edges in either structure; both run it
                assert cmp.hit_miss + cmp.t_diff <= 0.002 * len(o), cmp
            else:
                assert cmp.ours_wrong == 0, cmp


def test_icosphere_from_inside_no_escape():
    sc = make_scene("sphere", subdivisions=3)
    acc = wa.build(sc, KIND)
    rng = np.random.default_rng(5)
    v = sc.vertices.astype(np.float64)
    f = sc.faces
    targets = np.concatenate([v, 0.5 * (v[f[:, 0]] + v[f[:, 1]]), rng.normal(size=(3000, 3))])
    o = (rng.random((len(targets), 3)) - 0.5) * 0.5
    d = (targets - o).astype(np.float32)
    for any_hit in (False, True):
        h = acc.trace(o.astype(np.float32), d, any_hit=any_hit)
        assert np.all(h.prim >= 0), f"{np.sum(h.prim < 0)} rays escaped the closed sphere"


def test_negative_zero_directions(scenes):
    """Axis-parallel rays with -0.0 components behave like +0.0 (the reference's bug)."""
    sc = scenes["room"]
    acc = wa.build(sc, KIND)
    bf = wa.build(sc, "brute_force")
    rng = np.random.default_rng(11)
    lo, hi = sc.bounds
    n = 600
    o = (lo + rng.random((n, 3)) * (hi - lo)).astype(np.float32)
    d = np.zeros((n, 3), np.float32)
    axis = rng.integers(0, 3, n)
    d[np.arange(n), axis] = rng.choice([-1.0, 1.0], n)
    dneg = d.copy()
    dneg[d == 0.0] = -0.0
    assert np.signbit(dneg).sum() > n
    # snap some origins to voxel planes: the hardest starts
    h = np.array(acc.info.h, np.float32)
    bmin = acc._bmin
    o[: n // 3] = bmin + np.round((o[: n // 3] - bmin) / h) * h
    for dd in (d, dneg):
        for any_hit in (False, True):
            hh = acc.trace(o, dd, any_hit=any_hit)
            r = bf.trace(o, dd, any_hit=any_hit)
            cmp = wa.compare(hh, r, sc, o, dd, any_hit=any_hit)
            assert cmp.ours_wrong == 0, cmp
    a = acc.trace(o, d)
    b = acc.trace(o, dneg)
    assert np.array_equal(a.prim, b.prim) and np.array_equal(a.t, b.t)


def test_lattice_rays(scenes):
    """Origins on voxel lattice points, diagonal and axis-parallel directions through lattice
    points (corner and edge exits), with tmin > 0 and tiny tmax."""
    sc = scenes["room"]
    acc = wa.build(sc, KIND)
    bf = wa.build(sc, "brute_force")
    rng = np.random.default_rng(3)
    v = np.array(acc.stats["virtual_resolution"])
    h = np.array(acc.info.h, np.float32)
    k = rng.integers(0, v, size=(1500, 3))
    o = (acc._bmin + k.astype(np.float32) * h).astype(np.float32)
    dirs = np.array([[1, 1, 1], [-1, 1, 1], [1, -1, -1], [-1, -1, -1], [1, 0, 0], [0, -1, 0], [0, 0, 1],
                     [1, 1, 0], [0, -1, 1]], np.float32)
    d = (dirs[rng.integers(0, len(dirs), len(o))] * h).astype(np.float32)  # voxel diagonals: lattice points
    for tmin, tmax in ((0.0, np.inf), (3.0, np.inf), (0.0, 2.5), (1.0, 1.5)):
        for any_hit in (False, True):
            hh = acc.trace(o, d, tmin, tmax, any_hit=any_hit)
            r = bf.trace(o, d, tmin, tmax, any_hit=any_hit)
            cmp = wa.compare(hh, r, sc, o, d, tmin, tmax, any_hit=any_hit)
            assert cmp.ours_wrong == 0, (tmin, tmax, cmp)


@wp.kernel
def user_kernel(grid: IrregularGrid, origins: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3),
                out_t: wp.array(dtype=float), out_prim: wp.array(dtype=int)):
    i = wp.tid()
    hit = irregular_grid_closest_hit(grid, origins[i], dirs[i], 0.0, 1.0e30)
    out_t[i] = hit.t
    out_prim[i] = hit.prim


def test_user_kernel_query(scenes):
    sc = scenes["room"]
    acc = wa.build(sc, KIND)
    o, d = R.camera_rays(sc, 32, 24)
    n = len(o)
    out_t = wp.empty(n, dtype=float)
    out_prim = wp.empty(n, dtype=int)
    wp.launch(user_kernel, n, [acc.handle, wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), out_t, out_prim])
    ref = acc.trace(o, d, 0.0, 1.0e30)
    assert np.array_equal(out_prim.numpy(), ref.prim)
    assert np.array_equal(out_t.numpy(), ref.t)
    assert (ref.prim >= 0).mean() > 0.5


# ------------------------------------------------------------------ issue 9: conservative traversal
# The traversal walks the cells that the ray widened by its rounding error touches: a small dense
# object seen from far away, origins exactly on the real cell planes with rays lying in them, and
# interval ends at the hit must give exactly what brute force with the same triangle test gives
# (conftest.assert_finds_what_its_test_finds: same hit/miss, same closest t, oracle-judged excuses).

from conftest import assert_finds_what_its_test_finds, build_cached, warp_grid_planes  # noqa: E402,F401

def test_issue9_declared_planes_are_bit_exact(scenes):
    """planes() returns voxel planes exactly as the traversal computes them (cell_plane =
    grid_plane(bmin, h, k)): the top-level planes and faces of the expanded cell boxes."""
    for params in ({}, {"compress": False}):
        acc = wa.build(scenes["room"], KIND, **params)
        v = acc.stats["virtual_resolution"]
        for k, p in enumerate(acc.planes(10**6)):
            ref = warp_grid_planes(acc._bmin[k], acc.info.h[k], np.arange(v[k] + 1))
            assert np.isin(p, ref).all()
            top = ref[:: 1 << acc.stats["shift"]]
            assert np.isin(top, p).all()


def test_issue9_view_and_bounce_rays_exact(scenes):
    """Camera, shadow and diffuse rays of an inside view (the camera sits on voxel planes, so the start
    cube straddles them), exactly what brute force finds: the walk switches between box hops and the
    voxel supercover and must neither loop nor skip."""
    sc = make_scene("room", seed=0, n_boxes=3, n_spheres=2, sphere_subdivisions=2)
    o, d = R.camera_rays(sc, 48, 36, inside=True)
    ref = build_cached(sc, "brute_force", "cpu").trace(o, d)
    so, sd, stmax, _ = R.shadow_rays(sc, ref, o, d, light=R.default_light(sc, inside=True))
    do, dd, _ = R.diffuse_rays(sc, ref, o, d, seed=2)
    for params in ({}, {"expansion_subset_only": False}):
        assert_finds_what_its_test_finds(sc, KIND, params, o, d, label="camera")
        assert_finds_what_its_test_finds(sc, KIND, params, so, sd, 0.0, stmax, any_hit=True, label="shadow")
        assert_finds_what_its_test_finds(sc, KIND, params, do, dd, label="diffuse")


def test_broken_voxel_map_is_capped_not_a_hang():
    """Every loop has a cap: a voxel map whose words all point at a child block of themselves (a cycle
    no build makes) ends the look-up after S levels, and the rays say they were capped."""
    from warp_accel.scenes.procedural import icosphere

    v, f = icosphere(3)
    accel = wa.build(wa.Scene(v, f), KIND, flatten=False)
    assert accel.stats["shift"] >= 1
    o = np.tile(np.float32([0.01, 0.02, 5.0]), (8, 1))
    d = np.tile(np.float32([0.0, 0.0, -1.0]), (8, 1))
    assert accel.trace(o, d).capped == 0
    broken = wp.full(accel.handle.voxel_map.shape[0], (0 << 2) | 1, dtype=int, device=accel.device)
    accel.handle.voxel_map = broken
    with pytest.warns(RuntimeWarning, match="step cap"):
        hits = accel.trace(o, d)
    assert hits.capped == 8
