"""Procedural scenes (scenes/procedural.py) and ray generators (warp_accel/rays.py)."""

import math

import numpy as np
import pytest
import trimesh

import warp_accel as wa
from warp_accel.scenes.procedural import SCENE_NAMES, default_scene, make_scene, with_degenerates
from warp_accel import rays


def _tm(scene):
    return trimesh.Trimesh(scene.vertices, scene.faces, process=False)


def _cross_area(tri):
    t = tri.astype(np.float64)
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def _normals(scene, prim):
    t = scene.tri_vertices[prim].astype(np.float64)
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


# ---------------------------------------------------------------- scenes


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_valid_and_deterministic(name):
    a = make_scene(name, seed=3)
    b = make_scene(name, seed=3)
    c = make_scene(name, seed=4)
    assert isinstance(a, wa.Scene) and a.num_triangles > 0
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert not (a.vertices.shape == c.vertices.shape and np.array_equal(a.vertices, c.vertices))
    assert np.all(_cross_area(a.tri_vertices) > 0), "procedural scenes have no degenerate triangles"


@pytest.mark.parametrize("sub", [0, 1, 3])
def test_sphere_watertight(sub):
    s = make_scene("sphere", subdivisions=sub)
    assert s.num_triangles == 20 * 4**sub
    m = _tm(s)
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume > 0  # outward faces
    np.testing.assert_allclose(np.linalg.norm(s.vertices, axis=1), 1.0, rtol=1e-6)


@pytest.mark.parametrize("name", ["room", "stadium"])
def test_closed_scenes_watertight(name):
    assert _tm(make_scene(name)).is_watertight


def test_flat_has_zero_z_extent():
    lo, hi = make_scene("flat", z=0.7).bounds
    assert lo[2] == hi[2] == np.float32(0.7)
    assert hi[0] - lo[0] > 0.5 and hi[1] - lo[1] > 0.5


def test_stadium_ratio():
    s = make_scene("stadium")
    obj = s.tri_vertices[:-12].reshape(-1, 3)  # the box is the last 12 triangles
    obj_diag = np.linalg.norm(obj.max(0) - obj.min(0))
    assert 500 < s.diagonal / obj_diag < 3000
    assert s.num_triangles - 12 > 2000


def test_slivers_are_long_and_thin():
    s = make_scene("slivers", n=500)
    t = s.tri_vertices.astype(np.float64)
    long_edge = np.linalg.norm(t[:, 1] - t[:, 0], axis=1)
    assert np.all(long_edge >= 0.99)  # face to opposite face of the unit cube
    assert np.all(_cross_area(t) / long_edge**2 < 0.01)


def test_room_and_default_scene():
    s = make_scene("room")
    assert 2000 < s.num_triangles < 10000
    d = default_scene()
    assert 10000 <= d.num_triangles <= 50000
    lo, hi = s.bounds
    assert np.all(lo < np.asarray(s.view["eye"])) and np.all(np.asarray(s.view["eye"]) < hi)
    assert np.all(lo < np.asarray(s.light)) and np.all(np.asarray(s.light) < hi)


def test_unknown_scene():
    with pytest.raises(ValueError, match="unknown procedural scene"):
        make_scene("teapot")


def test_with_degenerates():
    s = make_scene("sphere", subdivisions=2)
    d = with_degenerates(s, 40, seed=1)
    assert d.num_triangles == s.num_triangles + 40
    assert np.array_equal(d.faces[: s.num_triangles], s.faces)
    area = _cross_area(d.tri_vertices[s.num_triangles:])
    assert (area == 0).sum() >= 30  # point, repeated-vertex and axis-aligned collinear ones are exact
    assert np.all(area < 1e-6 * s.diagonal**2)
    # still traceable and the reference agrees with the oracle
    o, dr = rays.random_rays(d, 500, seed=2)
    hm = wa.build(d, "warp_mesh").trace(o, dr)
    hb = wa.build(d, "brute_force").trace(o, dr)
    assert np.array_equal(hm.prim >= 0, hb.prim >= 0)


# ---------------------------------------------------------------- camera


def _basis(eye, target, up):
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    return f, r, np.cross(r, f)


def test_camera_fov_cone_and_layout():
    s = make_scene("sphere", subdivisions=1)
    W, H, fov = 40, 30, 50.0
    eye, target = np.array([3.0, 2.0, 4.0]), np.array([0.1, 0.0, -0.2])
    o, d = rays.camera_rays(s, W, H, eye=eye, target=target, fov=fov)
    assert o.shape == d.shape == (W * H, 3) and o.dtype == d.dtype == np.float32
    np.testing.assert_allclose(o, np.broadcast_to(eye, o.shape), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-5)
    f, r, u = _basis(eye, target, [0, 1, 0])
    th = math.tan(math.radians(fov) / 2)
    x, y, z = d @ r, d @ u, d @ f
    assert np.all(z > 0)
    assert np.all(np.abs(x / z) < th * W / H) and np.all(np.abs(y / z) < th)
    assert np.abs(x / z).max() > 0.95 * th * W / H and np.abs(y / z).max() > 0.95 * th  # fills the fov
    img_y = (y / z).reshape(H, W)
    img_x = (x / z).reshape(H, W)
    assert np.all(np.diff(img_y, axis=0) < 0)  # row 0 at the top
    assert np.all(np.diff(img_x, axis=1) > 0)  # left to right
    # the central direction points at the target (even W, H: average of the 4 middle pixels)
    mid = d.reshape(H, W, 3)[H // 2 - 1: H // 2 + 1, W // 2 - 1: W // 2 + 1].reshape(-1, 3).mean(0)
    assert np.dot(mid / np.linalg.norm(mid), f) > 1 - 1e-6


@pytest.mark.parametrize("name", ["sphere", "flat", "soup"])
def test_camera_default_outside_sees_whole_box(name):
    s = make_scene(name)
    W, H = 32, 24
    eye, target, up = rays.default_view(s, inside=False, aspect=W / H)
    o, d = rays.camera_rays(s, W, H)
    np.testing.assert_allclose(o[0], eye, rtol=1e-6)
    lo, hi = s.bounds
    assert not np.all((lo <= eye) & (eye <= hi))
    f, r, u = _basis(eye, target, up)
    th = math.tan(math.radians(60) / 2)
    corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])]) - eye
    z = corners @ f
    assert np.all(z > 0)
    assert np.all(np.abs(corners @ r / z) < th * W / H) and np.all(np.abs(corners @ u / z) < th)
    # and the scene is actually visible
    assert wa.build(s, "warp_mesh").trace(o, d).hit.mean() > 0.05


def test_camera_inside_default():
    s = make_scene("room")
    s.view = None  # use the box-derived default
    eye, target, _ = rays.default_view(s, inside=True)
    lo, hi = s.bounds
    assert np.all((lo < eye) & (eye < hi))
    assert eye[1] > 0.5 * (lo[1] + hi[1])  # slightly raised
    assert np.argmax(np.abs(target - eye)) == 0  # the room's longest horizontal axis is x
    o, d = rays.camera_rays(s, 16, 12, inside=True)
    h = wa.build(s, "warp_mesh").trace(o, d)
    assert h.hit.all()  # closed room: every ray hits something


def test_camera_bad_input():
    s = make_scene("sphere", subdivisions=0)
    with pytest.raises(ValueError):
        rays.camera_rays(s, 0, 10)
    with pytest.raises(ValueError):
        rays.camera_rays(s, 10, 10, fov=180)
    with pytest.raises(ValueError):
        rays.camera_rays(s, 10, 10, eye=(1, 1, 1), target=(1, 1, 1))
    with pytest.raises(TypeError):
        rays.camera_rays("room", 10, 10)


# ---------------------------------------------------------------- secondary rays


@pytest.fixture(scope="module")
def room_primary():
    s = make_scene("room")
    acc = wa.build(s, "warp_mesh")
    o, d = rays.camera_rays(s, 48, 36)
    return s, acc, o, d, acc.trace(o, d)


def _plane_dist(scene, prim, p):
    t = scene.tri_vertices[prim].astype(np.float64)
    return np.einsum("ij,ij->i", p.astype(np.float64) - t[:, 0], _normals(scene, prim))


def test_shadow_rays(room_primary):
    s, acc, o, d, h = room_primary
    light = rays.default_light(s)
    so, sd, tmax, mask = rays.shadow_rays(s, h, o, d)
    assert np.array_equal(mask, h.prim >= 0) and len(so) == mask.sum()
    np.testing.assert_allclose(so + sd, np.broadcast_to(light, so.shape), atol=1e-5 * s.diagonal)
    assert np.all((tmax < 1.0) & (tmax > 1.0 - 1e-4))
    # origins just off the surface, on the side the camera ray came from
    dist = _plane_dist(s, h.prim[mask], so)
    side = np.sign(np.einsum("ij,ij->i", _normals(s, h.prim[mask]), d[mask]))
    off = -dist * side
    assert np.all(off > 0) and np.all(off < 1e-3 * s.diagonal)
    # uncompacted: misses give tmax = 0 rays that never hit
    o2 = np.vstack([o[:5], [[100.0, 100.0, 100.0]]]).astype(np.float32)
    d2 = np.vstack([d[:5], [[0.0, 0.0, 1.0]]]).astype(np.float32)
    h2 = acc.trace(o2, d2)
    assert h2.prim[-1] == -1
    _, sd2, tmax2, m2 = rays.shadow_rays(s, h2, o2, d2, light=(0, 2, 0), compact=False)
    assert len(tmax2) == 6 and not m2[-1] and tmax2[-1] == 0.0 and np.any(sd2[-1] != 0)
    # traced as any-hit: some points are lit, some are shadowed by the objects
    occl = acc.trace(so, sd, tmax=tmax, any_hit=True).prim != -1
    assert 0.02 < occl.mean() < 0.9


def test_diffuse_cosine_distribution():
    s = make_scene("flat", res=4)
    n = 40000
    o = np.tile([[0.3, 0.4, 1.0]], (n, 1)).astype(np.float32)  # from above, looking down at the plane
    d = np.tile([[0.1, -0.2, -1.0]], (n, 1)).astype(np.float32)
    h = wa.build(s, "warp_mesh").trace(o, d)
    assert h.hit.all()
    do, dd, m, nrm = rays.diffuse_rays(s, h, o, d, seed=5, return_normals=True)
    assert m.all()
    np.testing.assert_allclose(nrm, np.broadcast_to([0, 0, 1], nrm.shape), atol=1e-6)  # faces the camera
    np.testing.assert_allclose(np.linalg.norm(dd, axis=1), 1.0, rtol=1e-5)
    c = dd[:, 2].astype(np.float64)
    assert np.all(c > 0)
    assert abs(c.mean() - 2 / 3) < 0.01  # E[cos] = 2/3 for a cosine-weighted hemisphere
    assert abs((c**2).mean() - 0.5) < 0.01
    assert abs(dd[:, 0].mean()) < 0.01 and abs(dd[:, 1].mean()) < 0.01  # no azimuth bias
    assert np.all(do[:, 2] > 0.25)  # offset above the plane z = 0.25
    # deterministic by seed
    again = rays.diffuse_rays(s, h, o, d, seed=5)[1]
    other = rays.diffuse_rays(s, h, o, d, seed=6)[1]
    assert np.array_equal(again, dd) and not np.array_equal(other, dd)


def test_diffuse_rays_hemisphere_room(room_primary):
    s, acc, o, d, h = room_primary
    do, dd, m = rays.diffuse_rays(s, h, o, d, seed=1)
    assert np.array_equal(m, h.prim >= 0)
    nrm = _normals(s, h.prim[m])
    nrm *= -np.sign(np.einsum("ij,ij->i", nrm, d[m]))[:, None]  # facing the incoming ray
    assert np.all(np.einsum("ij,ij->i", nrm, dd) > 0)
    off = _plane_dist(s, h.prim[m], do) * np.sign(np.einsum("ij,ij->i", _normals(s, h.prim[m]), nrm))
    assert np.all(off > 0)
    # a closed room: every bounce hits, and never its own (flat) triangle
    h2 = acc.trace(do, dd)
    assert h2.hit.all() and np.all(h2.prim != h.prim[m])


@pytest.mark.parametrize("scale,offset", [(1e-3, 0.0), (1.0, 1e5), (1e3, 0.0)])
def test_offsets_scale_with_scene(scale, offset):
    base = make_scene("sphere", subdivisions=2)
    s = base.transformed(scale=scale, offset=(offset, -offset, 0.5 * offset))
    c = 0.5 * (s.bounds[0] + s.bounds[1])
    o, d = rays.camera_rays(s, 24, 24, eye=c + 3.0 * scale * np.array([0.3, 0.4, 1.0]), target=c, fov=40)
    bf = wa.build(s, "brute_force")
    h = bf.trace(o, d)
    assert h.hit.mean() > 0.3
    do, dd, m = rays.diffuse_rays(s, h, o, d, seed=2)
    off = np.abs(_plane_dist(s, h.prim[m], do))
    eps = rays.EPS_REL * s.diagonal
    assert np.all(off > 0.5 * eps) and np.all(off < 3 * eps + 1e-5 * np.abs(c).max())
    # escaping the own triangle: outward bounces off a convex closed mesh hit nothing at all
    h2 = bf.trace(do, dd)
    assert not h2.hit.any()
    so, sd, tmax, _ = rays.shadow_rays(s, h, o, d, light=c + 10 * scale * np.array([0.3, 0.4, 1.0]))
    lit = bf.trace(so, sd, tmax=tmax, any_hit=True).prim == -1
    facing = np.einsum("ij,ij->i", _normals(s, h.prim[h.hit]), sd) > 0
    assert np.array_equal(lit, facing) or (lit != facing).mean() < 0.02  # grazing terminator only


def test_offset_ratio_exact():
    a = make_scene("room")
    b = a.transformed(scale=1000.0)
    b.view = {k: np.asarray(v) * 1000.0 for k, v in a.view.items()}  # transformed() drops the view
    ha = wa.build(a, "warp_mesh")
    hb = wa.build(b, "warp_mesh")
    oa, da = rays.camera_rays(a, 16, 12)
    ob, db = rays.camera_rays(b, 16, 12)
    h1, h2 = ha.trace(oa, da), hb.trace(ob, db)
    same = (h1.prim == h2.prim) & (h1.prim >= 0)
    assert same.mean() > 0.9
    offa = np.abs(_plane_dist(a, h1.prim[same], rays.diffuse_rays(a, h1, oa, da, compact=False)[0][same]))
    offb = np.abs(_plane_dist(b, h2.prim[same], rays.diffuse_rays(b, h2, ob, db, compact=False)[0][same]))
    np.testing.assert_allclose(offb / offa, 1000.0, rtol=0.05)


def test_random_rays():
    s = make_scene("soup", n=200)
    o, d = rays.random_rays(s, 20000, seed=7)
    assert o.shape == d.shape == (20000, 3) and o.dtype == np.float32
    lo, hi = s.bounds
    pad = 0.05 * s.diagonal
    assert np.all(o >= lo - pad - 1e-6) and np.all(o <= hi + pad + 1e-6)
    assert np.any(o < lo) and np.any(o > hi)  # the box is enlarged
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-5)
    assert np.all(np.abs(d.mean(0)) < 0.02)
    assert np.all(np.abs((d**2).mean(0) - 1 / 3) < 0.02)  # isotropic
    o2, d2 = rays.random_rays(s, 20000, seed=7)
    o3, _ = rays.random_rays(s, 20000, seed=8)
    assert np.array_equal(o, o2) and np.array_equal(d, d2) and not np.array_equal(o, o3)


def test_default_light_placement():
    for name in SCENE_NAMES:
        s = make_scene(name)
        L = rays.default_light(s)
        assert L.shape == (3,) and np.all(np.isfinite(L))
    s = make_scene("sphere")
    L = rays.default_light(s)
    lo, hi = s.bounds
    assert not np.all((lo <= L) & (L <= hi))  # outside a closed object


# ---------------------------------------------------------------- end to end


def test_room_camera_warp_mesh_vs_brute_force(room_primary):
    s, acc, o, d, hm = room_primary
    hb = wa.build(s, "brute_force").trace(o, d)
    assert hm.hit.all() and hb.hit.all()
    np.testing.assert_allclose(hm.t, hb.t, rtol=1e-5, atol=1e-6 * s.diagonal)
    diff = np.flatnonzero(hm.prim != hb.prim)
    assert len(diff) < 0.01 * len(o)
    for i in diff:  # only ties on a shared edge or vertex, at equal t
        shared = set(s.faces[hm.prim[i]]) & set(s.faces[hb.prim[i]])
        assert shared, f"ray {i}: prims {hm.prim[i]} vs {hb.prim[i]} share no vertex"
        assert abs(hm.t[i] - hb.t[i]) <= 1e-5 * hm.t[i]
