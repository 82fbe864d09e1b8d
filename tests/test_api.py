"""Public API: validation of bad input, loaders, registry, threading, reference conventions."""

import os

import numpy as np
import pytest
import trimesh
import warp as wp

import warp_accel as wa
from conftest import build_cached
from conftest import ALL_KINDS, STRUCTURE_KINDS, cuda_available

TRI_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
TRI_F = np.array([[0, 1, 2]], np.int32)


def test_kinds_registered():
    k = wa.kinds()
    assert k[0] == "warp_mesh" and "brute_force" in k
    with pytest.raises(ValueError, match="unknown structure kind"):
        wa.build(wa.Scene(TRI_V, TRI_F), "no_such_kind")


@pytest.mark.parametrize(
    "v,f,exc,msg",
    [
        (np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]], np.float32), TRI_F, ValueError, "NaN or inf"),
        (np.array([[0, 0, np.inf], [1, 0, 0], [0, 1, 0]], np.float32), TRI_F, ValueError, "NaN or inf"),
        (TRI_V, np.array([[0, 1, 3]]), ValueError, "only 3 vertices"),
        (TRI_V, np.array([[0, -1, 2]]), ValueError, "negative"),
        (TRI_V[:, :2], TRI_F, ValueError, "shape"),
        (TRI_V, np.array([[0, 1]]), ValueError, "shape"),
        (TRI_V.astype(np.int32), TRI_F, TypeError, "floating point"),
        (TRI_V, TRI_F.astype(np.float32), TypeError, "integers"),
        (TRI_V, np.zeros((0, 3), np.int32), ValueError, "empty"),
        (np.zeros((0, 3), np.float32), TRI_F, ValueError, "empty"),
        ("vertices", TRI_F, TypeError, "numpy array"),
        (np.full((3, 3), 1e39), TRI_F, ValueError, "float32"),
    ],
)
def test_scene_rejects_bad_input(v, f, exc, msg):
    with pytest.raises(exc, match=msg):
        wa.Scene(v, f)


def test_scene_accepts_warp_arrays():
    s = wa.Scene(wp.array(TRI_V, dtype=wp.vec3), wp.array(TRI_F.reshape(-1), dtype=wp.int32))
    assert s.num_triangles == 1 and s.vertices.shape == (3, 3)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_trace_rejects_bad_rays(kind):
    accel = wa.build(wa.Scene(TRI_V, TRI_F), kind)
    o = np.array([[0.2, 0.2, 1.0]], np.float32)
    d = np.array([[0.0, 0.0, -1.0]], np.float32)
    with pytest.raises(ValueError, match="zero"):
        accel.trace(o, np.zeros((1, 3), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        accel.trace(o, np.array([[np.nan, 0, 1]], np.float32))
    with pytest.raises(ValueError, match="NaN"):
        accel.trace(np.array([[np.nan, 0, 1]], np.float32), d)
    with pytest.raises(ValueError, match="tmin > tmax"):
        accel.trace(o, d, tmin=2.0, tmax=1.0)
    with pytest.raises(ValueError, match="shape"):
        accel.trace(o[:, :2], d)
    with pytest.raises(ValueError, match="leading shape"):
        accel.trace(np.repeat(o, 2, 0), d)
    with pytest.raises(TypeError, match="floating point"):
        accel.trace(o.astype(np.int32), d)
    with pytest.raises(ValueError, match="tmax"):
        accel.trace(o, d, tmax=np.ones(3))
    with pytest.raises(ValueError, match="threads"):
        accel.trace(o, d, threads=0)
    h = accel.trace(o, d)
    assert h.prim[0] == 0 and abs(h.t[0] - 1.0) < 1e-6
    # Warp's convention: u, v weight vertices 0 and 1 (hit point (0.2, 0.2) = 0.6 v0 + 0.2 v1 + 0.2 v2)
    assert abs(h.u[0] - 0.6) < 1e-6 and abs(h.v[0] - 0.2) < 1e-6


@pytest.mark.parametrize("kind", STRUCTURE_KINDS)
def test_unknown_parameter_rejected(kind):
    with pytest.raises(TypeError, match="unknown parameters"):
        wa.build(wa.Scene(TRI_V, TRI_F), kind, no_such_param=1)
    with pytest.raises(ValueError, match="triangle_test"):
        wa.build(wa.Scene(TRI_V, TRI_F), kind, triangle_test="sloppy")


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_threads_give_identical_results(kind):
    rng = np.random.default_rng(0)
    v = rng.random((600, 3)).astype(np.float32)
    f = rng.integers(0, 600, (200, 3))
    s = wa.Scene(v, f)
    accel = wa.build(s, kind)
    o = rng.random((5000, 3)).astype(np.float32)
    d = rng.normal(size=(5000, 3)).astype(np.float32)
    h1 = accel.trace(o, d, threads=1)
    h2 = accel.trace(o, d, threads=2)
    h4 = accel.trace(o, d, threads=4)
    for h in (h2, h4):
        np.testing.assert_array_equal(h1.t, h.t)
        np.testing.assert_array_equal(h1.prim, h.prim)
        np.testing.assert_array_equal(h1.cost, h.cost)
    assert (h1.prim >= 0).sum() > 100


def test_stats_have_build_time_and_exact_memory():
    s = wa.Scene(TRI_V, TRI_F)
    for kind in ALL_KINDS:
        a = wa.build(s, kind)
        assert a.stats["build_seconds"] >= 0.0
        assert a.stats["memory_bytes"] >= 36  # at least the triangle itself
        # one pass timer for every kind: named passes, inside the build's own time
        passes = a.stats["pass_seconds"]
        assert passes and all(t >= 0.0 for t in passes.values()), (kind, passes)
        assert sum(passes.values()) <= a.stats["build_seconds"] * 1.01 + 1e-4, (kind, passes)
    assert wa.build(s, "brute_force").stats["memory_bytes"] == 36


@pytest.mark.parametrize("ext", ["ply", "obj", "stl", "off", "glb"])
def test_load_scene_formats(tmp_path, ext):
    a = trimesh.creation.icosphere(subdivisions=1)
    b = trimesh.creation.box()
    b.apply_translation([3, 0, 0])
    if ext == "glb":
        path = tmp_path / "two.glb"
        trimesh.Scene([a, b]).export(path)
        expect = len(a.faces) + len(b.faces)
    else:
        path = tmp_path / f"one.{ext}"
        a.export(path)
        expect = len(a.faces)
    s = wa.load_scene(path)
    assert s.num_triangles == expect
    lo, hi = s.bounds
    assert np.all(lo >= -1.0001) and hi.max() <= (3.5001 if ext == "glb" else 1.0001)


def test_load_scene_missing_file():
    with pytest.raises(FileNotFoundError):
        wa.load_scene("/nonexistent/x.ply")


def test_scenes_dir_env(monkeypatch, tmp_path):
    monkeypatch.setenv("WARP_ACCEL_SCENES", str(tmp_path))
    assert wa.scenes_dir() == str(tmp_path)
    monkeypatch.delenv("WARP_ACCEL_SCENES")
    assert os.path.basename(wa.scenes_dir()) == "scenes"


def random_triangles_and_rays(seed, n_rays, n_triangles=100):
    """(scene, o, d): n_triangles triangles on 3 * n_triangles random vertices in the unit cube (shared
    at random), n_rays rays from points of the cube in random, not normalised, directions."""
    rng = np.random.default_rng(seed)
    n_vertices = 3 * n_triangles
    v = rng.random((n_vertices, 3)).astype(np.float32)
    s = wa.Scene(v, rng.integers(0, n_vertices, (n_triangles, 3)))
    o = rng.random((n_rays, 3)).astype(np.float32)
    d = rng.normal(size=(n_rays, 3)).astype(np.float32)
    return s, o, d


def test_fast_triangle_test_matches_watertight_off_edges():
    s, o, d = random_triangles_and_rays(1, 3000)
    w = wa.build(s, "brute_force").trace(o, d)
    fst = wa.build(s, "brute_force", triangle_test="fast").trace(o, d)
    cmp = wa.compare(fst, w, s, o, d)
    assert cmp.ours_wrong == 0 and cmp.ref_wrong == 0
    assert (w.prim >= 0).sum() > 300


def test_compare_detects_planted_errors():
    """The oracle must flag a wrong result: a dropped hit, a wrong t, and a phantom hit."""
    s, o, d = random_triangles_and_rays(2, 2000)
    ref = wa.build(s, "brute_force").trace(o, d)
    bad = wa.Hits(ref.t.copy(), ref.prim.copy(), ref.u.copy(), ref.v.copy(), ref.cost.copy())
    hit_idx = np.flatnonzero(ref.prim >= 0)
    miss_idx = np.flatnonzero(ref.prim < 0)
    bad.prim[hit_idx[0]] = -1
    bad.t[hit_idx[0]] = np.inf
    bad.t[hit_idx[1]] *= 1.5
    bad.prim[miss_idx[0]] = 0
    bad.t[miss_idx[0]] = 0.5
    cmp = wa.compare(bad, ref, s, o, d)
    assert cmp.ours_wrong == 3 and cmp.ref_wrong == 0
    assert set(cmp.ours_wrong_rays) == {int(hit_idx[0]), int(hit_idx[1]), int(miss_idx[0])}
    assert cmp.hit_miss == 2 and cmp.t_diff == 1


@pytest.mark.skipif(not cuda_available(), reason="needs a CUDA device (none on this machine)")
@pytest.mark.parametrize("kind", ALL_KINDS)
def test_cuda_matches_cpu(kind):
    """The same kernels on CUDA: identical structure decisions, results within the comparison tolerance."""
    s, o, d = random_triangles_and_rays(3, 4000, n_triangles=300)
    cpu = wa.build(s, kind, device="cpu").trace(o, d)
    gpu_accel = wa.build(s, kind, device="cuda:0")
    gpu = gpu_accel.trace(o, d)
    cmp = wa.compare(gpu, cpu, s, o, d)
    assert cmp.ours_wrong == 0 and cmp.ref_wrong == 0 and cmp.hit_miss == 0
    gpu_any = gpu_accel.trace(o, d, any_hit=True)
    cpu_any = wa.build(s, kind, device="cpu").trace(o, d, any_hit=True)
    np.testing.assert_array_equal(gpu_any.prim != -1, cpu_any.prim != -1)


@pytest.mark.parametrize("kind", ["bvh", "warp_mesh"])
def test_trace_input_kinds_and_shapes(kind):
    """numpy f32/f64, wp.array (vec3 and float (..., 3)), objects with __array__; leading shapes
    (H, W, 3) and a single (3,) ray; results identical to the (N, 3) float32 path, in the input's kind."""
    from warp_accel.scenes.procedural import make_scene
    from warp_accel import rays

    scene = make_scene("sphere", seed=0)
    accel = build_cached(scene, kind)
    o, d = rays.camera_rays(scene, 8, 6)
    ref = accel.trace(o, d)
    h = accel.trace(o.reshape(6, 8, 3).astype(np.float64), d.reshape(6, 8, 3).astype(np.float64))
    assert h.t.shape == (6, 8)
    np.testing.assert_array_equal(h.t.reshape(-1), ref.t)
    np.testing.assert_array_equal(h.prim.reshape(-1), ref.prim)
    one = accel.trace(o[5], d[5])
    assert one.t.shape == () and one.t == ref.t[5] and one.prim == ref.prim[5]
    # wp.array in -> wp.array out, on the structure's device, no host copy of the inputs
    ow = wp.array(o, dtype=wp.vec3, device=accel.device)
    dw = wp.array(d, dtype=wp.vec3, device=accel.device)
    hw = accel.trace(ow, dw)
    assert isinstance(hw.t, wp.array) and hw.t.device == accel.device
    np.testing.assert_array_equal(hw.t.numpy(), ref.t)
    np.testing.assert_array_equal(hw.hit.numpy(), ref.hit)
    hf = accel.trace(wp.array(o.reshape(6, 8, 3)), wp.array(d.reshape(6, 8, 3)))
    assert tuple(hf.t.shape) == (6, 8)
    np.testing.assert_array_equal(hf.t.numpy().reshape(-1), ref.t)
    # reuse of preallocated results
    again = accel.trace(ow, dw, out=hw)
    assert again is hw
    np.testing.assert_array_equal(hw.prim.numpy(), ref.prim)
    # any object numpy can read (__array__)

    class Wrapped:
        def __init__(self, a):
            self.a = a

        def __array__(self, dtype=None, copy=None):
            return self.a

    hx = accel.trace(Wrapped(o), Wrapped(d))
    np.testing.assert_array_equal(hx.t, ref.t)
    # per-ray intervals with the leading shape
    hs = accel.trace(o.reshape(6, 8, 3), d.reshape(6, 8, 3), tmax=np.full((6, 8), np.inf, np.float32))
    np.testing.assert_array_equal(hs.t.reshape(-1), ref.t)
    with pytest.raises(ValueError, match="leading shape"):
        accel.trace(o.reshape(6, 8, 3), d)
    with pytest.raises(TypeError, match="floating point"):
        accel.trace(wp.array(o.astype(np.int32)), dw)
    with pytest.raises(ValueError, match=r"ray \(2, 3\).*zero"):
        dd = d.reshape(6, 8, 3).copy()
        dd[2, 3] = 0.0
        accel.trace(o.reshape(6, 8, 3), dd)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_pickle_and_save_load_round_trip(kind, tmp_path):
    """Built structures pickle (multiprocessing, data loaders) and save/load; hits are bit-identical."""
    import pickle

    from warp_accel.scenes.procedural import make_scene
    from warp_accel import rays

    scene = make_scene("room")
    accel = build_cached(scene, kind)
    o, d = rays.camera_rays(scene, 24, 16)
    ref = accel.trace(o, d)
    back = pickle.loads(pickle.dumps(accel))
    accel.save(tmp_path / "a.wacc")
    loaded = wa.load(tmp_path / "a.wacc", device="cpu")
    for other in (back, loaded):
        assert other.kind == kind and other.stats["memory_bytes"] == accel.stats["memory_bytes"]
        h = other.trace(o, d)
        for f in ("t", "prim", "u", "v", "cost"):
            np.testing.assert_array_equal(getattr(h, f), getattr(ref, f))


def test_import_changes_no_warp_setting():
    import subprocess
    import sys

    code = ("import warp as wp; before = (wp.config.log_level, wp.config.mode, wp._src.context.runtime); "
            "import warp_accel; after = (wp.config.log_level, wp.config.mode, wp._src.context.runtime); "
            "assert before == after, (before, after)")
    subprocess.run([sys.executable, "-c", code], check=True)


@wp.kernel
def _eval_points(mesh: wp.uint64, prim: wp.array(dtype=int), u: wp.array(dtype=float), v: wp.array(dtype=float),
                 out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    if prim[i] >= 0:
        out[i] = wp.mesh_eval_position(mesh, prim[i], u[i], v[i])


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_barycentrics_in_warps_convention(kind):
    """wp.mesh_eval_position(mesh, prim, u, v) with our (u, v) gives the hit point o + t d."""
    from warp_accel.scenes.procedural import make_scene
    from warp_accel import rays

    scene = make_scene("room")
    o, d = rays.camera_rays(scene, 32, 24)
    h = build_cached(scene, kind).trace(o, d)
    mesh = wp.Mesh(points=wp.array(scene.vertices, dtype=wp.vec3), indices=wp.array(scene.faces.reshape(-1), dtype=int))
    out = wp.zeros(len(o), dtype=wp.vec3)
    wp.launch(_eval_points, len(o), [mesh.id, wp.array(h.prim), wp.array(h.u), wp.array(h.v), out])
    m = h.prim >= 0
    assert m.mean() > 0.5
    p = o[m].astype(np.float64) + h.t[m, None].astype(np.float64) * d[m]
    err = np.linalg.norm(out.numpy()[m] - p, axis=1)
    assert err.max() < 1e-4 * scene.diagonal, err.max()


@pytest.mark.parametrize("kind", ["bvh", "uniform_grid", "warp_mesh"])
def test_full_hit_record_against_float64(kind):
    """fields=("normal", "point", "geom_id"): unit geometric normals (winding order, or facing the
    ray), points on the triangle, mesh ids; checked in float64."""
    from warp_accel.scenes.procedural import make_scene
    from warp_accel import rays

    base = make_scene("room")
    half = base.num_triangles // 2
    scene = wa.Scene(base.vertices, base.faces, mesh_ids=(np.arange(base.num_triangles) >= half).astype(np.int32),
                     mesh_names=["first", "second"])
    o, d = rays.camera_rays(scene, 32, 24)
    accel = wa.build(scene, kind)
    h = accel.trace(o, d, fields=("normal", "point", "geom_id"))
    hf = accel.trace(o, d, fields=("normal",), face_forward=True)
    assert h.point.shape == (len(o), 3) and hf.point is None
    m = h.prim >= 0
    tv = scene.tri_vertices[h.prim[m]].astype(np.float64)
    n = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(h.normal[m], n, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", hf.normal[m], d[m]) <= 0)
    p = o[m].astype(np.float64) + h.t[m, None] * d[m]
    assert np.abs(h.point[m] - p).max() < 1e-4 * scene.diagonal
    np.testing.assert_array_equal(h.geom_id[m], (h.prim[m] >= half).astype(np.int32))
    assert np.all(h.geom_id[~m] == -1) and np.isnan(h.normal[~m]).all()
    with pytest.raises(ValueError, match="unknown fields"):
        accel.trace(o, d, fields=("colour",))


def test_load_scene_keeps_meshes(tmp_path):
    """glTF nodes and OBJ objects become mesh ids with names; transforms applied."""
    a = trimesh.creation.box()
    b = trimesh.creation.icosphere(1)
    sc = trimesh.Scene()
    sc.add_geometry(a, node_name="box")
    sc.add_geometry(b, node_name="ball", transform=trimesh.transformations.translation_matrix([3.0, 0, 0]))
    for ext in ("glb", "obj"):
        p = tmp_path / f"two.{ext}"
        sc.export(p)
        s = wa.load_scene(p)
        assert s.num_triangles == len(a.faces) + len(b.faces)
        counts = sorted(np.bincount(s.mesh_ids).tolist())
        assert counts == sorted([len(a.faces), len(b.faces)]) and len(s.mesh_names) == 2
        ball = np.bincount(s.mesh_ids).tolist().index(len(b.faces))
        centre = s.vertices[s.faces[s.mesh_ids == ball]].reshape(-1, 3).mean(axis=0)
        assert abs(centre[0] - 3.0) < 0.1  # the node's transform was applied
    s = wa.Scene.from_trimesh(sc)
    assert s.mesh_names == ["box", "ball"] and s.num_triangles == 92
    s2 = wa.Scene.from_meshes([(a.vertices, a.faces), (b.vertices, b.faces)], names=["a", "b"])
    assert s2.mesh_names == ["a", "b"] and (s2.mesh_ids[: len(a.faces)] == 0).all()
    (tmp_path / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n")
    with pytest.raises(ValueError, match="broken.ply"):
        wa.load_scene(tmp_path / "broken.ply")
    (tmp_path / "points.ply").write_bytes(trimesh.PointCloud(np.random.rand(10, 3)).export(file_type="ply"))
    with pytest.raises(ValueError, match="points.ply"):
        wa.load_scene(tmp_path / "points.ply")


@pytest.mark.parametrize("traversal", ["ordered", "heap"])
def test_step_cap_is_reported_not_hidden(traversal):
    """A traversal stopped by its step cap says so: hits.capped, stats["capped_rays"], a RuntimeWarning
    (an error in this suite). Forced here by lowering the bound the cap is derived from."""
    from warp_accel.scenes.procedural import icosphere

    v, f = icosphere(2)
    accel = wa.build(wa.Scene(v, f), "bvh", traversal=traversal)
    o = np.tile(np.float32([0.01, 0.02, 5.0]), (16, 1))
    d = np.tile(np.float32([0.0, 0.0, -1.0]), (16, 1))
    assert accel.trace(o, d).capped == 0
    accel.handle.num_nodes = 2  # the cap: far fewer node visits than the walk needs
    with pytest.warns(RuntimeWarning, match="step cap"):
        hits = accel.trace(o, d)
    assert hits.capped == 16 and accel.stats["capped_rays"] == 16
