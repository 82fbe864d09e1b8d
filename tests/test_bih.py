"""bih: structural invariants (numpy, small scenes: every triangle in exactly one leaf, the planes are
the exact bounds of the triangles below them, each leaf's triangles inside its clip box), the cost
model and the budget, and ray-by-ray agreement with brute_force (the float64 oracle judges)."""

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from warp_accel.kernels import bih as K
from warp_accel.kernels.geometry import Hit  # noqa: F401  (the user kernel's return type)
from warp_accel.params import BudgetError
from warp_accel.scenes.procedural import make_scene

from conftest import build_cached, check_against

SCENES = ["sphere", "room", "soup", "flat"]
_scenes = {}


def scene(name):
    if name not in _scenes:
        if name == "identical":
            v = np.tile(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.5]], np.float32), (300, 1))
            _scenes[name] = wa.Scene(v, np.arange(900, dtype=np.int32).reshape(300, 3), name="identical")
        elif name == "big_soup":  # large overlapping triangles: children's intervals overlap a lot
            _scenes[name] = make_scene("soup", seed=4, n=3000, size=0.4)
        else:
            _scenes[name] = make_scene(name, seed=2)
    return _scenes[name]


def tri_boxes(s):
    tv = s.vertices[s.faces].astype(np.float32)
    return tv.min(1), tv.max(1)


def decode(accel):
    w = accel.arrays["nodes"].numpy().reshape(-1, 3)
    return w, w.view(np.float32)


def rays(s, rng, n):
    lo, hi = s.bounds
    ext = np.maximum(hi - lo, 1e-3)
    o = (lo - 0.1 * ext + rng.random((n, 3)) * ext * 1.2).astype(np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    return o, d


# ---------------------------------------------------------------- structure
@pytest.mark.parametrize("split", ["middle", "sah"])
@pytest.mark.parametrize("name", SCENES + ["identical", "big_soup"])
def test_every_triangle_in_one_leaf_inside_its_clip_box(name, split):
    s = scene(name)
    a = build_cached(s, "bih", split=split)
    n = s.num_triangles
    leaves = a.leaves()
    ids = np.concatenate([p for _, _, p in leaves])
    assert np.array_equal(np.sort(ids), np.arange(n)), "each triangle exactly once"
    assert a.stats["references"] == n and a.stats["refs_per_triangle"] == 1.0
    assert a.stats["nodes"] == 2 * a.stats["leaves"] - 1 and all(len(p) > 0 for _, _, p in leaves)
    tlo, thi = tri_boxes(s)
    for lo, hi, p in leaves:
        assert (tlo[p] >= lo).all() and (thi[p] <= hi).all()
    # exact memory: 12-byte nodes, tri_ids, the triangles (leaf order); no reference list
    assert a.stats["memory_bytes"] == 12 * a.stats["nodes"] + 4 * n + 36 * n
    assert a.stats["memory_bytes"] <= a.build_bytes_estimate()


@pytest.mark.parametrize("split", ["middle", "sah"])
@pytest.mark.parametrize("name", ["room", "identical", "big_soup"])
def test_planes_are_the_bounds_of_the_triangles_below(name, split):
    """Left plane = max of the left subtree's triangle boxes on the node's axis, right plane = min
    of the right subtree's (bit for bit); planes() returns exactly these (plus the root box)."""
    s = scene(name)
    a = build_cached(s, "bih", split=split)
    w, f = decode(a)
    tlo, thi = tri_boxes(s)
    ids = a.arrays["tri_ids"].numpy()
    m = len(w)
    lo = np.zeros((m, 3), np.float32)
    hi = np.zeros((m, 3), np.float32)
    leaf = (w[:, 0] & 3) == 3
    for i in reversed(range(m)):  # breadth-first: children come after their parent
        if leaf[i]:
            p = ids[(w[i, 0] >> 2): (w[i, 0] >> 2) + w[i, 1]]
            lo[i], hi[i] = tlo[p].min(0), thi[p].max(0)
        else:
            c = w[i, 0] >> 2
            assert c > i
            ax = w[i, 0] & 3
            assert f[i, 1] == hi[c, ax] and f[i, 2] == lo[c + 1, ax]
            lo[i], hi[i] = np.minimum(lo[c], lo[c + 1]), np.maximum(hi[c], hi[c + 1])
    declared = a.planes()
    inner = ~leaf
    for k in range(3):
        mine = np.concatenate([f[inner & ((w[:, 0] & 3) == k), 1], f[inner & ((w[:, 0] & 3) == k), 2]])
        assert np.isin(mine, declared[k]).all()
    if name == "big_soup":  # the case the traversal must handle: overlapping children
        assert (f[inner, 1] > f[inner, 2]).sum() > 0


@pytest.mark.parametrize("split", ["middle", "sah"])
def test_coincident_centres_split_by_index(split):
    a = build_cached(scene("identical"), "bih", max_leaf_size=4, cost_ratio=1e6, split=split)
    assert a.stats["max_leaf_refs"] <= 4 and a.stats["depth"] >= 6


def test_sah_bins_validated_and_budgeted():
    s = scene("room")
    with pytest.raises(ValueError):
        wa.build(s, "bih", split="sah", bins=K.MAX_BINS + 1)
    with pytest.raises(ValueError):
        wa.build(s, "bih", split="median")
    mid = build_cached(s, "bih", split="middle")
    assert build_cached(s, "bih", split="sah").build_bytes_estimate() > mid.build_bytes_estimate()


def test_deterministic():
    s = scene("soup")
    a, b = wa.build(s, "bih"), wa.build(s, "bih")
    assert np.array_equal(a.arrays["nodes"].numpy(), b.arrays["nodes"].numpy())
    assert np.array_equal(a.arrays["tri_ids"].numpy(), b.arrays["tri_ids"].numpy())


def test_cost_model_decides_leaves():
    """Leaves come from the SAH on the planes: a costlier intersection splits further; the depth
    limit forces leaves; max_leaf_size bounds leaves unless the depth limit is reached."""
    s = scene("room")
    cheap = build_cached(s, "bih", cost_ratio=0.05)
    dear = build_cached(s, "bih", cost_ratio=20.0)
    assert cheap.stats["leaves"] < dear.stats["leaves"]
    assert build_cached(s, "bih").stats["max_leaf_refs"] <= 16
    shallow = build_cached(s, "bih", max_depth=3)
    assert shallow.stats["depth"] <= 3 and shallow.stats["leaves"] <= 8
    assert build_cached(s, "bih").stats["max_depth"] == int(round(2 * np.log2(s.num_triangles) + 8))


def test_fewer_references_and_less_memory_than_kdtree():
    s = scene("room")
    b, k = build_cached(s, "bih"), build_cached(s, "kdtree")
    assert k.stats["references"] >= s.num_triangles == b.stats["references"]
    assert b.stats["memory_bytes"] < k.stats["memory_bytes"]


def test_bad_parameters_and_budget_before_building():
    s = scene("room")
    with pytest.raises(TypeError):
        wa.build(s, "bih", max_leaf_size=2.5)
    with pytest.raises(ValueError):
        wa.build(s, "bih", cost_ratio=0.0)
    with pytest.raises(ValueError):
        wa.build(s, "bih", max_depth=K.STACK_SIZE + 1)
    with pytest.raises(TypeError):
        wa.build(s, "bih", leaf_size=4)
    with pytest.raises(BudgetError, match="max_memory_bytes"):
        wa.build(s, "bih", max_memory_bytes=100 * s.num_triangles)


# ---------------------------------------------------------------- rays
@pytest.mark.parametrize("name", ["room", "big_soup", "identical"])
@pytest.mark.parametrize("params", [{}, {"split": "middle", "max_leaf_size": 1, "cost_ratio": 1e6}],
                         ids=["default", "middle-leaf1"])
def test_agrees_with_brute_force(name, params):
    s = scene(name)
    rng = np.random.default_rng(5)
    o, d = rays(s, rng, 3000)
    tmax = np.where(rng.random(3000) < 0.3, rng.random(3000) * 2.0, np.inf).astype(np.float32)
    tmin = np.where(rng.random(3000) < 0.3, rng.random(3000) * 0.5, 0.0).astype(np.float32)
    tmax = np.maximum(tmax, tmin)
    for any_hit in (False, True):
        cmp, hits = check_against(s, "bih", o, d, tmin, tmax, any_hit=any_hit, **params)
        assert cmp.ref_wrong == 0, cmp
        assert cmp.ours_wrong == 0, f"bih errors on rays {cmp.ours_wrong_rays[:10]}: {cmp}"
        assert hits.capped == 0


def test_closest_hit_continues_past_the_near_child():
    """Two overlapping children: a big slanted triangle (left by its centre) is hit first by the
    traversal, a small one (right) lies in front of it along the ray; the closest is still found."""
    v = np.float32([[0, 0, -1], [2, 0, 1], [0, 2, 1],  # big, slanted: centre x = 1, box x [0, 2]
                    [1.3, 0.2, -0.5], [1.5, 0.2, -0.5], [1.3, 0.4, -0.5],  # small: centre x = 1.4
                    [5, 5, 5], [5.1, 5, 5], [5, 5.1, 5]])
    s = wa.Scene(v, np.arange(9, dtype=np.int32).reshape(3, 3), name="overlap")
    a = wa.build(s, "bih", max_leaf_size=1, cost_ratio=1e6, split="middle")
    o = np.float32([[1.35, 0.25, -5.0]])
    d = np.float32([[0.0, 0.0, 1.0]])
    h = a.trace(o, d)
    w, f = decode(a)
    assert (w[:, 0] & 3 == 0).any() and (f[:, 1] > f[:, 2])[(w[:, 0] & 3) == 0].any()  # overlapping x planes
    assert h.prim[0] == 1 and abs(h.t[0] - 4.5) < 1e-5
    r = build_cached(s, "brute_force").trace(o, d)
    assert h.prim[0] == r.prim[0]


def test_user_kernel_unscaled_directions_match_trace():
    """bih_closest_hit / bih_any_hit in a user kernel rescale any direction length exactly."""
    s = scene("room")
    a = build_cached(s, "bih")
    rng = np.random.default_rng(9)
    o, d = rays(s, rng, 500)
    d = d * np.float32(1e-3)

    @wp.kernel(module="unique", module_options={"enable_backward": False})  # compile time
    def user(h: K.Bih, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3), t: wp.array(dtype=float),
             prim: wp.array(dtype=int), occ: wp.array(dtype=int)):
        i = wp.tid()
        r = K.bih_closest_hit(h, o[i], d[i], 0.0, 1.0e30)
        t[i] = r.t
        prim[i] = r.prim
        q = K.bih_any_hit(h, o[i], d[i], 0.0, 1.0e30)
        occ[i] = wp.where(q.prim != -1, 1, 0)

    t = wp.empty(500, dtype=float)
    prim = wp.empty(500, dtype=int)
    occ = wp.empty(500, dtype=int)
    wp.launch(user, 500, [a.handle, wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), t, prim, occ])
    ref = a.trace(o, d)
    assert np.array_equal(prim.numpy(), ref.prim)
    assert np.allclose(t.numpy(), ref.t, rtol=1e-6, equal_nan=False)
    assert np.array_equal(occ.numpy() == 1, ref.prim >= 0)
