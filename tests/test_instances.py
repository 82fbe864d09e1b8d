"""Instances (two-level scenes): against the same scene flattened into one mesh, watertight under
non-uniform scale + rotation + mirroring, bad input, update_transforms, in-kernel queries.

The float32 transform error bound asserted on t (u = 2^-24; A, b the float64 transform, M = A^-1,
c = -M b, |.| elementwise, n the unit normal of the hit triangle, t in units of the world d):

  instanced: the object ray o' = fl(M32 o + c32), d' = fl(M32 d) is the exact object ray of the world
    ray (o + A e_o, d + A e_d) with |e_o| <= 5u (|M||o| + |c|), |e_d| <= 4u |M||d| (float32 dot products
    plus the rounding of M and c); the bottom then computes the exact t of that ray (float64 plane
    distance of exact float32 data) rounded once: |t_inst - t*| |n.d| <= |A e_o| + t |A e_d| + u t |n.d|
  flattened: vertices fl32(A v + b) move by <= u |A v + b|; the hit point is a convex combination:
    |t_flat - t*| |n.d| <= u max_k |A v_k + b| + u t |n.d|
  so |t_inst - t_flat| <= 2 (|A e_o| + t |A e_d| + u max_k |w_k|) / |n.d| + 4 u t,
  twice the first-order terms for second-order terms and float64 roundoff in the bound itself."""

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from warp_accel import rays as R
from warp_accel.scenes.procedural import icosphere, make_scene

U = 2.0**-24

_cache = {}


def cached(key, fn):
    if key not in _cache:
        _cache[key] = fn()
    return _cache[key]


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:  # a proper rotation; mirroring comes from the scales
        q[:, 0] = -q[:, 0]
    return q


def affine(lin, trans):
    t = np.eye(4)
    t[:3, :3] = lin
    t[:3, 3] = trans
    return t


def bottoms(kind):
    """Two different scenes of one kind: a closed sphere and an open triangle soup."""
    def make():
        v, f = icosphere(2)
        sphere = wa.Scene(v, f, name="ico2")
        soup = make_scene("soup", seed=4, n=300, size=0.15)
        return wa.build(sphere, kind), wa.build(soup, kind)
    return cached(("bottoms", kind), make)


def field_transforms(seed=0, n=14):
    """A grid of instances with random rotations, non-uniform scales (some mirrored), plus a small
    sphere nested in a big one (overlapping world boxes, disjoint geometry)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n - 2):
        s = rng.uniform(0.4, 1.6, size=3) * np.where(rng.random(3) < 0.25, -1.0, 1.0)
        lin = random_rotation(rng) @ np.diag(s)
        pos = np.array([k % 4, (k // 4) % 3, 0.3 * (k % 2)], float) * 4.0 + rng.uniform(-0.3, 0.3, 3)
        out.append((k % 2, affine(lin, pos)))
    c = np.array([20.0, 3.0, -5.0])
    out.append((0, affine(2.5 * random_rotation(rng), c)))
    out.append((0, affine(np.diag([1.0, -0.7, 1.3]) @ random_rotation(rng), c + 0.1)))
    return out


def build_field(kind, seed=0):
    def make():
        b = bottoms(kind)
        items = [(b[which], t) for which, t in field_transforms(seed)]
        return wa.build_instances(items)
    return cached(("field", kind, seed), make)


def field_rays(flat, n=3000, seed=3):
    """Camera rays over the whole field, plus rays from random points of the box towards random
    points of random instances' boxes (many hits, many near misses)."""
    o1, d1 = R.camera_rays(flat, 48, 36)
    rng = np.random.default_rng(seed)
    lo, hi = flat.bounds
    o2 = rng.uniform(lo - 1.0, hi + 1.0, size=(n, 3))
    ids = rng.integers(0, int(flat.mesh_ids.max()) + 1, size=n)
    tri = flat.tri_vertices
    blo = np.stack([tri[flat.mesh_ids == i].reshape(-1, 3).min(0) for i in range(ids.max() + 1)])
    bhi = np.stack([tri[flat.mesh_ids == i].reshape(-1, 3).max(0) for i in range(ids.max() + 1)])
    target = blo[ids] + rng.random((n, 3)) * (bhi[ids] - blo[ids])
    d2 = target - o2
    return np.concatenate([o1, o2]).astype(np.float32), np.concatenate([d1, d2]).astype(np.float32)


def t_bound(inst, o, d, t, instance, tri_world):
    """Per-ray bound on |t_inst - t_flat| (module docstring); tri_world (n, 3, 3) float64."""
    T = inst.transforms[instance]
    A = T[:, :3, :3]
    b = T[:, :3, 3]
    M = np.linalg.inv(A)
    c = -np.einsum("nij,nj->ni", M, b)
    aA, aM = np.abs(A), np.abs(M)
    ao, ad = np.abs(o), np.abs(d)
    e_o = 5 * U * np.einsum("nij,nj->ni", aA, np.einsum("nij,nj->ni", aM, ao) + np.abs(c))
    e_d = 4 * U * np.einsum("nij,nj->ni", aA, np.einsum("nij,nj->ni", aM, ad))
    e_w = U * np.linalg.norm(tri_world, axis=2).max(axis=1)
    nrm = np.cross(tri_world[:, 1] - tri_world[:, 0], tri_world[:, 2] - tri_world[:, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    cos = np.abs(np.sum(nrm * d, axis=1))
    return 2 * (np.linalg.norm(e_o, axis=1) + t * np.linalg.norm(e_d, axis=1) + e_w) / cos + 4 * U * t


KINDS = ["bvh", "brute_force", "kdtree", "uniform_grid", "two_level_grid", "irregular_grid"]


@pytest.mark.parametrize("kind", KINDS + ["warp_mesh"])
def test_matches_flattened_scene(kind):
    """The field traced as instances of `kind` against the flattened mesh traced with brute force."""
    inst = build_field(kind)
    flat = inst.flatten()  # the same for every kind: same scenes, same transforms
    offsets = inst.triangle_offsets()
    o, d = field_rays(flat)
    ref = cached("flat_hits", lambda: wa.build(flat, "brute_force").trace(o, d))
    hits = inst.trace(o, d)
    hit, ref_hit = hits.prim >= 0, ref.prim >= 0
    assert ref_hit.sum() > 1000 and (~ref_hit).sum() > 500, "the rays must both hit and miss"
    np.testing.assert_array_equal(hit, ref_hit)
    np.testing.assert_array_equal(hits.instance >= 0, hit)
    m = np.flatnonzero(hit)
    # prim and instance map to the flattened triangle; a different triangle only next to a shared edge
    mapped = offsets[hits.instance[m]] + hits.prim[m]
    same = mapped == ref.prim[m]
    faces = flat.faces
    for k in np.flatnonzero(~same):
        assert set(faces[mapped[k]]) & set(faces[ref.prim[m][k]]), "a non-adjacent triangle was hit"
    assert same.mean() > 0.995
    assert np.all(flat.mesh_ids[ref.prim[m]][same] == hits.instance[m][same])
    # t within the derived float32 transform error bound (both triangles' normals considered)
    o64, d64 = o[m].astype(np.float64), d[m].astype(np.float64)
    t = ref.t[m].astype(np.float64)
    tv = flat.tri_vertices.astype(np.float64)
    bound = np.maximum(t_bound(inst, o64, d64, t, hits.instance[m], tv[ref.prim[m]]),
                       t_bound(inst, o64, d64, t, hits.instance[m], tv[mapped]))
    err = np.abs(hits.t[m].astype(np.float64) - t)
    worst = float(np.max(err / bound))
    assert worst <= 1.0, f"t error {worst:.3g} x the bound"
    assert np.all(hits.u[m] >= -1e-6) and np.all(hits.v[m] >= -1e-6)
    # the interval: just before the flattened hit (by more than the bound) -> miss; just after -> hit
    before = np.full(len(o), 1.0, np.float32)
    after = np.full(len(o), 1.0, np.float32)
    before[m] = (t - bound * 1.01) * (1 - 1e-6)
    after[m] = (t + bound * 1.01) * (1 + 1e-6)
    sel = m[before[m] > 0]
    h_before = inst.trace(o[sel], d[sel], tmax=before[sel])
    h_after = inst.trace(o[sel], d[sel], tmax=after[sel])
    assert np.all(h_after.prim >= 0)
    assert np.all(h_before.prim == -1)  # the first hit lies within the bound of the flattened one
    # any-hit: the same hit/miss; tmin past every hit -> nothing
    a = inst.trace(o, d, any_hit=True)
    np.testing.assert_array_equal(a.prim != -1, hit)  # warp_mesh any-hit: prim -2 (face unknown)
    assert np.all(a.instance[hit] >= 0)
    far = inst.trace(o, d, tmin=1e6)
    assert np.all(far.prim == -1) and np.all(far.instance == -1) and np.all(np.isinf(far.t))


def watertight_rays(lin, trans, v, f, rng):
    """Rays from inside the instanced sphere through every world-space vertex and edge midpoint."""
    w = v @ lin.T + trans
    targets = np.concatenate([w, 0.5 * (w[f[:, 0]] + w[f[:, 1]]), 0.5 * (w[f[:, 1]] + w[f[:, 2]]),
                              0.5 * (w[f[:, 2]] + w[f[:, 0]])])
    c = trans + lin @ ((rng.random(3) - 0.5) * 0.2)
    o = np.repeat(c[None], len(targets), 0)
    return o.astype(np.float32), (targets - c).astype(np.float32)


@pytest.mark.parametrize("kind", KINDS)
def test_watertight_under_transforms(kind):
    """A closed icosphere under non-uniform scale + rotation + mirroring, three placements: rays
    from inside each one through all its vertices and edge midpoints all hit it (0 leaks)."""
    v, f = icosphere(3)
    accel = cached(("ico3", kind), lambda: wa.build(wa.Scene(v, f, name="ico3"), kind))
    rng = np.random.default_rng(7)
    placements = [
        affine(random_rotation(rng) @ np.diag([1.7, -0.6, 1.1]), [0.0, 0.0, 0.0]),  # mirrored
        affine(random_rotation(rng) @ np.diag([0.3, 2.2, -1.4]), [5.0, -1.0, 2.0]),
        affine(random_rotation(rng) @ np.diag([-40.0, 25.0, 60.0]), [300.0, 120.0, -90.0]),
    ]
    inst = wa.build_instances([(accel, t) for t in placements])
    for k, t in enumerate(placements):
        o, d = watertight_rays(t[:3, :3], t[:3, 3], v, f, rng)
        h = inst.trace(o, d)
        leaks = int((h.prim < 0).sum())
        assert leaks == 0, f"{kind}: {leaks} of {len(o)} rays leaked out of instance {k}"
        assert np.all(h.instance == k)
        a = inst.trace(o, d, any_hit=True)
        assert np.all(a.prim != -1)


def test_bad_input():
    bf, soup_bf = bottoms("brute_force")
    bv, _ = bottoms("bvh")
    good = np.eye(4)
    nan = good.copy()
    nan[1, 2] = np.nan
    singular = np.diag([1.0, 0.0, 1.0, 1.0])
    rank2 = affine([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]], [0, 0, 0])
    near = np.diag([1.0, 1e-7, 1.0, 1.0])
    projective = good.copy()
    projective[3, 0] = 0.1
    cases = [(nan, "NaN"), (singular, "singular"), (rank2, "singular"), (near, "nearly singular"),
             (projective, "not affine"), (np.eye(3), "shape"), (np.full((4, 4), np.inf), "NaN or inf")]
    for t, what in cases:
        with pytest.raises(ValueError, match=what):
            wa.build_instances([(bf, good), (bf, t)])
    with pytest.raises(ValueError, match="overflows float32"):
        wa.build_instances([(bf, affine(np.eye(3), [1e39, 0, 0]))])
    with pytest.raises(TypeError):
        wa.build_instances([(bf, "identity")])
    with pytest.raises(ValueError, match="no instances"):
        wa.build_instances([])
    with pytest.raises(ValueError, match="one bottom kind"):
        wa.build_instances([(bf, good), (bv, good)])
    with pytest.raises(TypeError, match="built structure"):
        wa.build_instances([(bf.scene, good)])
    inst = wa.build_instances([(bf, good), (soup_bf, good)])
    with pytest.raises(TypeError, match="nested"):
        wa.build_instances([(inst, good)])
    # instances on different devices: a shallow copy claiming another device
    other = object.__new__(type(bf))
    other.__dict__.update(bf.__dict__)
    other.device = "cuda:7"
    with pytest.raises(ValueError, match="different devices"):
        wa.build_instances([(bf, good), (other, good)])
    with pytest.raises(ValueError, match="2 instances"):
        inst.update_transforms([good])
    with pytest.raises(ValueError, match="singular"):
        inst.update_transforms([good, singular])
    with pytest.raises(ValueError, match="mode"):
        inst.update_transforms([good, good], mode="fast")
    # bad rays raise as in Accel.trace
    with pytest.raises(ValueError, match="direction is zero"):
        inst.trace(np.zeros((2, 3), np.float32), np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match="tmin > tmax"):
        inst.trace(np.zeros((1, 3)), np.ones((1, 3)), tmin=2.0, tmax=1.0)


def test_update_transforms_refit_and_rebuild():
    bv, soup_bv = bottoms("bvh")
    items = field_transforms(seed=1)
    inst = wa.build_instances([((bv, soup_bv)[w], t) for w, t in items])
    bottom_arrays = [id(a) for a in bv.arrays.values()]
    rng = np.random.default_rng(5)
    moved = []
    for _, t in items:
        t2 = t.copy()
        t2[:3, :3] = random_rotation(rng) @ t[:3, :3]
        t2[:3, 3] += rng.uniform(-3, 3, 3)
        moved.append(t2)
    fresh = wa.build_instances([((bv, soup_bv)[w], t) for (w, _), t in zip(items, moved)])
    o, d = field_rays(fresh.flatten())
    ref = fresh.trace(o, d)
    for mode in ("refit", "rebuild", "auto"):
        inst.update_transforms(moved, mode=mode)
        assert inst.stats["top_update"] in ((mode,) if mode != "auto" else ("refit", "refit+rebuild"))
        assert inst.stats["update_seconds"] > 0
        h = inst.trace(o, d)
        np.testing.assert_array_equal(h.t, ref.t)
        np.testing.assert_array_equal(h.prim, ref.prim)
        np.testing.assert_array_equal(h.instance, ref.instance)
        inst.update_transforms([t for _, t in items], mode="rebuild")  # back to the start
    np.testing.assert_allclose(inst.transforms, np.stack([t for _, t in items]))
    assert [id(a) for a in bv.arrays.values()] == bottom_arrays  # bottoms untouched
    # a large motion makes the refit worse than a rebuild (SAH), which auto then rebuilds
    shuffled = [moved[k] for k in rng.permutation(len(moved))]
    inst.update_transforms(shuffled, mode="refit")
    refit_sah = inst.stats["top_sah"]
    inst.update_transforms(shuffled, mode="rebuild")
    assert inst.stats["top_sah"] <= refit_sah * 1.0001


def test_in_kernel_query_matches_trace():
    """A user kernel (Warp's default options) calling the overloaded instances_closest_hit /
    instances_any_hit on the handle: the same hits as trace (t within float32 FMA differences)."""
    from warp_accel.kernels.instances import instances_any_hit, instances_closest_hit

    inst = build_field("bvh")
    H = inst.handle_type

    @wp.kernel(module="unique")
    def user(h: H, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3), t: wp.array(dtype=float),
             prim: wp.array(dtype=int), ins: wp.array(dtype=int), occ: wp.array(dtype=int)):
        i = wp.tid()
        r = instances_closest_hit(h, o[i], d[i], 0.0, 1.0e30)
        t[i] = r.t
        prim[i] = r.prim
        ins[i] = r.instance
        a = instances_any_hit(h, o[i], d[i], 0.0, 1.0e30)
        occ[i] = wp.where(a.prim != -1, 1, 0)

    o, d = field_rays(inst.flatten())
    n = len(o)
    out = [wp.empty(n, dtype=float), wp.empty(n, dtype=int), wp.empty(n, dtype=int), wp.empty(n, dtype=int)]
    wp.launch(user, n, [inst.handle, wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), *out])
    t, prim, ins, occ = (a.numpy() for a in out)
    ref = inst.trace(o, d)
    np.testing.assert_array_equal(prim >= 0, ref.prim >= 0)
    np.testing.assert_array_equal(occ == 1, ref.prim >= 0)
    hit = ref.prim >= 0
    assert np.mean((prim == ref.prim) & (ins == ref.instance)) > 0.995
    np.testing.assert_allclose(t[hit], ref.t[hit], rtol=1e-4)


def test_conventions_single_instance_and_shapes():
    """One instance (a leaf root), (H, W, 3) numpy and wp.array inputs, per-ray intervals, threads."""
    bf, _ = bottoms("brute_force")
    t = affine(np.diag([2.0, 1.0, -1.0]), [0.5, 0.0, 0.0])
    inst = wa.build_instances([(bf, t)])
    assert inst.stats["instances"] == 1 and inst.stats["memory_bytes"] > 0
    o = np.zeros((4, 5, 3), np.float32)
    o[..., 0] = -10.0
    o[..., 1] = np.linspace(-1.2, 1.2, 5)[None, :]
    d = np.zeros_like(o)
    d[..., 0] = 1.0
    h = inst.trace(o, d)
    assert h.t.shape == (4, 5) and h.instance.shape == (4, 5)
    ref = wa.build(inst.flatten(), "brute_force").trace(o, d)
    np.testing.assert_array_equal(h.prim, ref.prim)
    np.testing.assert_allclose(h.t, ref.t, rtol=1e-5)
    hw = inst.trace(wp.array(o.reshape(-1, 3), dtype=wp.vec3), wp.array(d.reshape(-1, 3), dtype=wp.vec3),
                    tmax=np.full(20, 100.0, np.float32), threads=2)
    assert isinstance(hw.t, wp.array) and isinstance(hw.instance, wp.array)
    np.testing.assert_array_equal(hw.prim.numpy(), h.prim.reshape(-1))
    np.testing.assert_array_equal(hw.t.numpy(), h.t.reshape(-1))
    # direction length does not matter: t scales with it
    h2 = inst.trace(o, d * 1e-3)
    np.testing.assert_allclose(h2.t[h.prim >= 0], h.t[h.prim >= 0] * 1e3, rtol=1e-5)
