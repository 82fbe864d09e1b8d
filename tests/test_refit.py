"""Dynamic scenes: BVH refit (bounds bottom-up, topology kept) and ``update`` for every kind.

Oracle: a refitted structure must return exactly what brute force on the moved triangles returns
(the robustness suite's rule), and its boxes must be exactly the boxes of what they hold."""

import numpy as np
import pytest

import warp_accel as wa
from conftest import assert_finds_what_its_test_finds, kind_variants, STRUCTURE_KINDS
from warp_accel import rays as R
from warp_accel.scenes.procedural import icosphere, torus


def base_scene():
    v1, f1 = icosphere(3)
    v2, f2 = torus((2.5, 0.0, 0.0), 1.0, 0.3)
    return wa.Scene.from_meshes([(v1, f1), (v2, f2)], name="sphere+torus")


def moved(scene, frame):
    """A smooth wave plus a rigid motion of the second mesh: boxes change, nothing is degenerate."""
    v = scene.vertices.astype(np.float64)
    w = v.copy()
    w[:, 2] += 0.3 * np.sin(2.0 * v[:, 0] + frame) * np.cos(1.5 * v[:, 1])
    second = np.zeros(len(v), bool)
    second[np.unique(scene.faces[scene.mesh_ids == 1])] = True
    a = 0.7 * frame
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    w[second] = (w[second] - [2.5, 0, 0]) @ rot.T + [2.5 - 0.8 * frame, 0.4 * frame, 0.0]
    return scene.with_vertices(w.astype(np.float32))


def scrambled(scene, seed=0):
    """Vertex positions shuffled: the largest motion a fixed topology can see (boxes span the scene)."""
    rng = np.random.default_rng(seed)
    return scene.with_vertices(scene.vertices[rng.permutation(len(scene.vertices))])


def rays_for(scene, seed=0):
    o, d = R.random_rays(scene, 3000, seed=seed)
    co, cd = R.camera_rays(scene, 40, 30)
    return np.concatenate([o, co]), np.concatenate([d, cd])


def wide_boxes_are_exact(accel):
    """Every used lane's box is the union of what it holds: a leaf's triangles or a child's lanes."""
    h = accel.handle
    w = h.wnodes.numpy()
    prim = h.prim_idx.numpy()
    tv = accel.scene.tri_vertices
    bits = h.leaf_bits
    for i in range(len(w)):
        for k in range(4):
            if w["count"][i][k] < 0:
                continue
            r = int(w["ref"][i][k])
            if r >= 0:
                used = w["count"][r] >= 0
                lo = np.array([w["lo_" + c][r][used].min() for c in "xyz"])
                hi = np.array([w["hi_" + c][r][used].max() for c in "xyz"])
            else:
                code = -1 - r
                first, count = code >> bits, (code & ((1 << bits) - 1)) + 1
                pts = tv[prim[first:first + count]].reshape(-1, 3)
                lo, hi = pts.min(axis=0), pts.max(axis=0)
            got_lo = np.array([w["lo_" + c][i][k] for c in "xyz"])
            got_hi = np.array([w["hi_" + c][i][k] for c in "xyz"])
            assert np.array_equal(got_lo, lo) and np.array_equal(got_hi, hi), f"wide node {i} lane {k}"


def test_refit_to_the_same_vertices_changes_nothing():
    s = base_scene()
    a = wa.build(s, "bvh", traversal="ordered", any_traversal="wide4")
    nodes, wnodes = a.handle.nodes.numpy().copy(), a.handle.wnodes.numpy().copy()
    lo, hi, abs_max = tuple(a.handle.root_lo), tuple(a.handle.root_hi), a.handle.abs_max
    a.refit(s.vertices.copy())
    assert a.stats["update"] == "refit" and a.stats["refit_sah_growth"] == 1.0
    assert np.array_equal(a.handle.nodes.numpy(), nodes) and np.array_equal(a.handle.wnodes.numpy(), wnodes)
    assert (tuple(a.handle.root_lo), tuple(a.handle.root_hi), a.handle.abs_max) == (lo, hi, abs_max)


@pytest.mark.parametrize("kind,params", kind_variants(["bvh"]))
def test_refitted_bvh_finds_what_brute_force_finds(kind, params):
    s = base_scene()
    accel = wa.build(s, kind, **params)
    for frame, scene in enumerate([moved(s, 1), moved(s, 2), scrambled(s)]):
        accel.refit(scene.vertices)
        assert accel.stats["update"] == "refit" and accel.stats["refits"] == frame + 1
        o, d = rays_for(scene, seed=frame)
        assert_finds_what_its_test_finds(scene, kind, params, o, d, accel=accel, label=f"refit frame {frame}")
        if accel.keeps_wide():
            wide_boxes_are_exact(accel)
        if accel.keeps_binary():
            fresh = wa.build(scene, "bvh", **params)  # same boxes as a build wherever the topology agrees
            nd = accel.handle.nodes.numpy()
            assert np.all(nd["lo"] <= scene.vertices.max(axis=0)) and np.all(nd["hi"] >= scene.vertices.min(axis=0))
            assert np.array_equal(nd["lo"][0], fresh.handle.nodes.numpy()["lo"][0])


def test_refit_by_levels_equals_the_serial_walk():
    """The GPU's one-launch-per-level refit (forced here on the CPU) gives the same boxes."""
    s = base_scene()
    target = moved(s, 3)
    serial = wa.build(s, "bvh", traversal="stackless", any_traversal="wide4")
    serial.refit(target.vertices)
    by_level = wa.build(s, "bvh", traversal="stackless", any_traversal="wide4")
    by_level._refit_by_level = True
    by_level.refit(target.vertices)
    assert np.array_equal(serial.handle.nodes.numpy(), by_level.handle.nodes.numpy())
    assert np.array_equal(serial.handle.wnodes.numpy(), by_level.handle.wnodes.numpy())


def test_quality_loss_is_measured_and_auto_rebuilds():
    s = base_scene()
    a = wa.build(s, "bvh")
    assert a.update(moved(s, 1).vertices) == "refit"
    assert 1.0 <= a.stats["refit_sah_growth"] < a.param("rebuild_growth")
    # scrambled vertices: every box spans the scene, the SAH cost explodes, auto mode rebuilds
    assert a.update(scrambled(s).vertices) == "refit+rebuild"
    assert a.stats["update"] == "refit+rebuild" and a.stats["tree_sah_cost"] == a.stats["build_tree_sah_cost"]
    forced = wa.build(s, "bvh")
    assert forced.update(scrambled(s).vertices, mode="refit") == "refit"
    assert forced.stats["refit_sah_growth"] > 2.0
    assert forced.update(moved(s, 1).vertices, mode="rebuild") == "rebuild"


@pytest.mark.parametrize("kind", ["warp_mesh"] + STRUCTURE_KINDS)
def test_update_for_every_kind(kind):
    s = base_scene()
    target = moved(s, 2)
    accel = wa.build(s, kind)
    done = accel.update(target.vertices)
    assert done == ("refit" if kind in ("warp_mesh", "bvh") else "rebuild") == accel.stats["update"]
    assert accel.stats["update_seconds"] > 0.0 and accel.scene.vertices is not s.vertices
    o, d = rays_for(target, seed=5)
    if kind == "warp_mesh":
        ref = wa.build(target, "warp_mesh").trace(o, d)
        got = accel.trace(o, d)
        assert np.array_equal(got.t, ref.t) and np.array_equal(got.prim, ref.prim)
    else:
        assert_finds_what_its_test_finds(target, kind, {}, o, d, accel=accel, label="update")
    if not accel.can_refit():
        with pytest.raises(ValueError, match="cannot refit"):
            accel.update(target.vertices, mode="refit")


def test_refit_rejects_bad_input():
    s = base_scene()
    a = wa.build(s, "bvh")
    with pytest.raises(ValueError, match="topology"):
        a.refit(s.vertices[:-1])
    bad = s.vertices.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        a.refit(bad)
    with pytest.raises(TypeError, match="floating point"):
        a.refit(s.vertices.astype(np.int32))
    with pytest.raises(ValueError, match="overflow"):
        a.refit(np.full(s.vertices.shape, 1e39))
    with pytest.raises(ValueError, match="mode"):
        a.update(s.vertices, mode="sometimes")
    # nothing was changed by the refused calls
    assert a.scene is s and "update" not in a.stats
