"""hashed_grid: the table against its oracles (the uniform grid's cells and references, a numpy FNV-1 /
multiplicative hash, the load factor), exact memory, probe bounds and the cap, ray-by-ray agreement
with brute force (and the uniform grid's walk: the same cells in the same order), bad parameters and
budgets, and a user kernel calling the in-kernel query."""

import numpy as np
import pytest

import warp_accel as wa
from warp_accel.kernels.hashed_grid import hashed_grid_any_hit, hashed_grid_closest_hit
from warp_accel.params import BudgetError
from warp_accel.scenes.procedural import make_scene

import conftest
from conftest import assert_finds_what_its_test_finds, random_box_rays, unit, warp_grid_planes

KIND = "hashed_grid"
SEED = 23
HASHES = ("fnv1", "multiplicative")


def soup_scene(n=40, size=0.4, seed=SEED):
    return conftest.soup_scene(n, size, seed)


def box_points(scene, rng, n, grow=0.1):
    return conftest.box_points(scene, rng, n, grow)


def fnv1_slot(x, y, z, bits):
    """Reference FNV-1 (32-bit, multiply then xor, bytes of x, y, z little-endian) xor-folded to bits."""
    h = 2166136261
    for v in (x, y, z):
        for b in range(4):
            h = (h * 16777619) & 0xFFFFFFFF
            h ^= ((int(v) & 0xFFFFFFFF) >> (8 * b)) & 0xFF
    if bits == 0:
        return 0
    mask, r = (1 << bits) - 1, 0
    while h:
        r ^= h & mask
        h >>= bits
    return r


def mult_slot(key, bits):
    return 0 if bits == 0 else ((int(key) * 2654435769) & 0xFFFFFFFF) >> (32 - bits)


def table(g):
    h = g.handle
    return h.slot_start.numpy(), h.cell_keys.numpy(), h.cell_begin.numpy(), h.refs.numpy()


# ------------------------------------------------------------------ the table against its oracles
@pytest.mark.parametrize("hash", HASHES)
@pytest.mark.parametrize("density,load_factor", [(3.0, 1.0), (20.0, 0.5), (0.5, 4.0)])
def test_table_matches_uniform_grid(hash, density, load_factor):
    s = soup_scene(30)
    g = wa.build(s, KIND, hash=hash, density=density, load_factor=load_factor)
    u = wa.build(s, "uniform_grid", density=density)
    # the same grid as the uniform grid
    for k in ("resolution", "grid_lo", "cell_size", "cells", "references"):
        assert g.stats[k] == u.stats[k], k
    starts, keys, begin, refs = table(g)
    m = g.stats["stored_cells"]
    ranges, urefs = u.handle.ranges.numpy(), u.handle.refs.numpy()
    nonempty = np.flatnonzero(ranges[:, 1] > ranges[:, 0])
    # stored cells: exactly the uniform grid's non-empty cells, each once
    assert len(keys) == m == len(nonempty) and np.array_equal(np.sort(keys), nonempty)
    # k from the load factor: the smallest power of two with m / slots <= load_factor
    slots = g.stats["slots"]
    assert len(starts) == slots + 1 and slots == 1 << g.stats["table_bits"]
    assert m / slots <= load_factor and (slots == 1 or m / (slots // 2) > load_factor)
    # buckets: CSR over the entries; each entry in the bucket of its hash; keys ascending in a bucket
    assert starts[0] == 0 and starts[-1] == m and np.all(np.diff(starts) >= 0)
    rx, ry, _ = g.stats["resolution"]
    lengths = np.diff(starts)
    for sl in np.flatnonzero(lengths):
        bucket = keys[starts[sl]:starts[sl + 1]]
        assert np.all(np.diff(bucket) > 0)
        for key in bucket:
            x, y, z = key % rx, (key // rx) % ry, key // (rx * ry)
            want = fnv1_slot(x, y, z, g.stats["table_bits"]) if hash == "fnv1" else mult_slot(key, g.stats["table_bits"])
            assert want == sl
    # references: each entry's, in order, are the uniform grid's for that cell
    assert begin[0] == 0 and begin[m] == len(refs) == len(urefs) and np.all(np.diff(begin) > 0)
    for j, key in enumerate(keys):
        assert np.array_equal(refs[begin[j]:begin[j + 1]], urefs[ranges[key, 0]:ranges[key, 1]])
    # collision statistics
    assert g.stats["max_probe"] == lengths.max() and g.stats["slots_used"] == np.count_nonzero(lengths)
    assert g.stats["mean_probe_stored"] == pytest.approx((lengths * (lengths + 1) / 2).sum() / m)
    # exact memory: slots + entries (key, first reference) + references + triangles
    assert g.stats["memory_bytes"] == (slots + 1) * 4 + m * 4 + (m + 1) * 4 + len(refs) * 4 + s.num_triangles * 36
    assert set(g.stats["pass_seconds"]) >= {"count", "scan", "emit", "sort", "unique", "slots", "buckets", "entries"}


@pytest.mark.parametrize("hash", HASHES)
def test_probe_stats_every_cell(hash):
    """Every cell of the grid looked up by the traversal's own lookup: the stored ones found with their
    rank in the bucket, the empty ones missed after at most max_probe keys, nothing past the cap."""
    g = wa.build(make_scene("sphere", subdivisions=3), KIND, hash=hash, density=10.0)
    p = g.probe_stats()
    m = g.stats["stored_cells"]
    assert p["found"] == m and p["empty"] == g.stats["cells"] - m and p["capped"] == 0
    assert p["found_mean"] == pytest.approx(g.stats["mean_probe_stored"])
    assert p["found_max"] == g.stats["max_probe"] and p["empty_max"] <= g.stats["max_probe"]
    assert 0.0 < p["empty_mean"] <= g.stats["max_probe"]


def test_build_is_deterministic():
    s = soup_scene(80, size=0.3)
    for hash in HASHES:
        a, b = wa.build(s, KIND, hash=hash), wa.build(s, KIND, hash=hash)
        for x, y in zip(table(a), table(b)):
            assert np.array_equal(x, y)


def test_memory_below_uniform_grid_on_sparse_scenes():
    """Surfaces in a box fill few of the cells: the table keeps them in less than the dense ranges,
    and the gap grows with the resolution (stored cells ~ res^2, all cells ~ res^3)."""
    gaps = []
    for density in (3.0, 30.0):
        s = make_scene("stadium", subdivisions=3)
        g, u = wa.build(s, KIND, density=density), wa.build(s, "uniform_grid", density=density)
        assert g.stats["occupancy"] < 0.35
        assert g.stats["memory_bytes"] < u.stats["memory_bytes"]
        shared = s.num_triangles * 36 + g.stats["references"] * 4
        gaps.append((u.stats["memory_bytes"] - shared) / (g.stats["memory_bytes"] - shared))
    assert gaps[1] > gaps[0] > 1.0


# ------------------------------------------------------------------ agreement with brute force
@pytest.mark.parametrize("hash", HASHES)
@pytest.mark.parametrize("triangle_test", ["watertight", "fast"])
def test_agrees_with_brute_force_soup(hash, triangle_test):
    rng = np.random.default_rng(SEED)
    s = soup_scene(300, size=0.3)
    o, d = random_box_rays(s, rng, 3000, grow=0.1)
    params = dict(hash=hash, triangle_test=triangle_test)
    assert_finds_what_its_test_finds(s, KIND, params, o, d, label="soup")
    # the uniform grid's walk over the same cells and references: the same cost ray by ray
    g = wa.build(s, KIND, **params)
    u = wa.build(s, "uniform_grid", mailbox=False, triangle_test=triangle_test)
    a, b = g.trace(o, d), u.trace(o, d)
    assert np.array_equal(a.cost, b.cost) and np.array_equal(a.t, b.t) and np.array_equal(a.prim, b.prim)


@pytest.mark.parametrize("hash", HASHES)
def test_agrees_sphere_intervals_and_scaled_directions(hash):
    rng = np.random.default_rng(SEED + 1)
    s = make_scene("sphere", subdivisions=3)
    n = 3000
    o = box_points(s, rng, n, grow=0.5)
    d = unit(rng.normal(size=(n, 3))) * rng.uniform(0.1, 10.0, (n, 1)).astype(np.float32)
    tmin = rng.uniform(0.0, 0.5, n).astype(np.float32)
    tmax = np.where(rng.random(n) < 0.5, np.inf, rng.uniform(0.5, 3.0, n)).astype(np.float32)
    assert_finds_what_its_test_finds(s, KIND, dict(hash=hash, load_factor=4.0), o, d, tmin, tmax, label="sphere")


def test_sparse_scene_fine_grid_beyond_uniform_budget():
    """Teapot in a stadium at a resolution whose dense cells do not fit the budget: the hashed grid
    builds within it and finds exactly what brute force finds, from near and far."""
    s = make_scene("stadium", subdivisions=3)
    params = dict(density=3000.0, max_memory_bytes=24 * 2**20)
    with pytest.raises(BudgetError):
        wa.build(s, "uniform_grid", **params)
    rng = np.random.default_rng(SEED + 2)
    n = 2000
    near = rng.uniform([-1.5, 0.05, -1.5], [1.5, 1.5, 1.5], (n // 2, 3))
    far = rng.uniform([-400, 1, -400], [400, 300, 400], (n // 2, 3))
    o = np.concatenate([near, far]).astype(np.float32)
    target = rng.uniform([-0.6, 0.0, -0.6], [0.6, 0.8, 0.6], (n, 3))
    d = unit(np.where(rng.random((n, 1)) < 0.7, target - o, rng.normal(size=(n, 3))))
    h = assert_finds_what_its_test_finds(s, KIND, params, o, d, label="stadium")
    assert (h.prim >= 0).all() and (h.prim < s.num_triangles - 12).sum() > n // 4  # the teapot, not only walls


def test_single_triangle_and_misses():
    s = wa.Scene(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32), np.array([[0, 1, 2]]))
    g = wa.build(s, KIND)
    assert g.stats["stored_cells"] >= 1
    o = np.array([[0.2, 0.2, 1.0], [0.2, 0.2, -1.0], [0.9, 0.9, 1.0], [10.0, 10.0, 10.0]], np.float32)
    d = np.array([[0, 0, -1], [0, 0, 1], [0, 0, -1], [1, 0, 0]], np.float32)
    h = g.trace(o, d)
    assert h.prim.tolist() == [0, 0, -1, -1] and h.cost[3] == 0
    assert h.t[0] == pytest.approx(1.0) and h.t[1] == pytest.approx(1.0)


def test_broken_table_is_capped_not_wrong():
    """A lookup never compares more than max_probe keys: with the cap forced below the longest bucket
    the traversal reports capped rays (RuntimeWarning, stats) instead of scanning on."""
    s = soup_scene(200, size=0.3)
    g = wa.build(s, KIND, load_factor=16.0)  # long buckets
    assert g.stats["max_probe"] >= 3
    g.handle.max_probe = 1
    rng = np.random.default_rng(SEED + 3)
    o = box_points(s, rng, 500)
    with pytest.warns(RuntimeWarning, match="step cap"):
        h = g.trace(o, unit(rng.normal(size=(500, 3))))
    assert h.capped > 0 and g.stats["capped_rays"] == h.capped


# ------------------------------------------------------------------ parameters and budgets
@pytest.mark.parametrize("params", [
    dict(density=0.0), dict(density=float("nan")), dict(load_factor=0.0), dict(load_factor=100.0),
    dict(hash="crc32"), dict(max_resolution=0), dict(max_memory_bytes=0), dict(max_memory_bytes=1000),
])
def test_bad_params_raise_value_error(params):
    with pytest.raises(ValueError):
        wa.build(soup_scene(50), KIND, **params)


@pytest.mark.parametrize("params", [dict(density="2"), dict(hash=1), dict(load_factor=None), dict(mailbox=True)])
def test_bad_param_types_raise_type_error(params):
    with pytest.raises(TypeError):
        wa.build(soup_scene(50), KIND, **params)


def test_budget_checked_before_the_table():
    s = soup_scene(50, size=1.0)
    g = wa.build(s, KIND, density=20.0, load_factor=0.25)
    slots = g.stats["slots"]
    # a budget that holds the references and their sort, not the 4x oversized table
    need_refs = s.num_triangles * 36 + g.stats["references"] * 28
    with pytest.raises(BudgetError, match="slots"):
        wa.build(s, KIND, density=20.0, load_factor=0.25, max_memory_bytes=need_refs + slots * 2)
    with pytest.raises(BudgetError, match="references"):
        wa.build(s, KIND, density=20.0, max_memory_bytes=need_refs - 1)


def test_planes_are_the_traversals():
    g = wa.build(make_scene("room", seed=0, n_boxes=2, n_spheres=1, sphere_subdivisions=2), KIND)
    planes = g.planes(10**6)
    for k in range(3):
        n = int(g.stats["resolution"][k])
        assert np.array_equal(planes[k], warp_grid_planes(g.stats["grid_lo"][k], g.stats["cell_size"][k],
                                                          np.arange(n + 1)))


# ------------------------------------------------------------------ in-kernel use from a user kernel
def test_user_kernel_calls_in_kernel_query():
    rng = np.random.default_rng(SEED + 4)
    s = make_scene("sphere", subdivisions=2)
    g = wa.build(s, KIND, hash="multiplicative")
    n = 1000
    o = box_points(s, rng, n, grow=0.5)
    d = unit(rng.normal(size=(n, 3)))
    # the module-level named funcs (what the docs show), not query_funcs()
    ref = conftest.assert_user_kernel_matches_trace(g, o, d, hashed_grid_closest_hit, hashed_grid_any_hit)
    assert 0 < (ref.prim >= 0).sum() < n
