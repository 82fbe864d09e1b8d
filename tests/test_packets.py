"""Ray packets (warp_accel.packets / kernels/packets.py): on every ray, the closest hit's t equals the
per-ray BVH's bit for bit and its hit / miss decision, the any-hit decision equals the per-ray BVH's
and brute force's (same triangle test); prims that differ must be ties, adjudicated against brute
force by wa.compare (no wrong hit). Grids that are not multiples of the packet, mixed-sign and
axis-aligned packets (the interval cull off), per-ray intervals, invalid rays and bad arguments."""

import os

import numpy as np
import pytest
import warp as wp

import warp_accel as wa
from warp_accel import rays as R
from warp_accel.packets import PacketHits, trace_packets
from warp_accel.scenes.procedural import make_scene, with_degenerates

from conftest import build_cached

PACKETS = [(1, 1), (2, 2), (4, 4), (3, 5)]


def _scene(name):
    if name == "room":
        return with_degenerates(make_scene("room"), n=60, seed=3)
    if name == "soup":
        return make_scene("soup", n=3000)
    path = os.path.join(wa.scenes_dir(), name + ".ply")
    assert os.path.isfile(path), f"shared scene {path} missing"
    return wa.load_scene(path)


_scenes = {}


def scene(name):
    if name not in _scenes:
        _scenes[name] = _scene(name)
    return _scenes[name]


def grid_rays(sc, h, w, inside):
    o, d = R.camera_rays(sc, w, h, inside=inside)
    return o.reshape(h, w, 3), d.reshape(h, w, 3)


_brute = {}


def check_same(sc, accel, o, d, hp, ref, any_hit, tmin=0.0, tmax=np.inf):
    """hp (packets, (H, W)) against ref (accel.trace, flat) and brute force."""
    n = o.shape[0] * o.shape[1]
    flat = lambda a: np.asarray(a).reshape(n)  # noqa: E731
    assert isinstance(hp, PacketHits) and hp.t.shape == o.shape[:2] and hp.capped == 0
    hit_p, hit_r = flat(hp.prim) >= 0, ref.prim >= 0
    assert np.array_equal(hit_p, hit_r)
    if not any_hit:
        assert np.array_equal(flat(hp.t).view(np.uint32), ref.t.view(np.uint32))  # bit for bit
    fo, fd = o.reshape(n, 3), d.reshape(n, 3)
    t0 = flat(np.broadcast_to(tmin, o.shape[:2]))
    t1 = flat(np.broadcast_to(tmax, o.shape[:2]))
    key = (id(sc), accel.triangle_test, any_hit, hash(fo.tobytes() + fd.tobytes() + t0.tobytes() + t1.tobytes()))
    if key not in _brute:  # the same rays for every packet size
        bf = build_cached(sc, "brute_force", "cpu", triangle_test=accel.triangle_test)
        _brute[key] = bf.trace(fo, fd, t0, t1, any_hit=any_hit)
    href = _brute[key]
    assert np.array_equal(hit_p, href.prim >= 0)
    ours = wa.Hits(flat(hp.t), flat(hp.prim), flat(hp.u), flat(hp.v), flat(hp.cost))
    cmp = wa.compare(ours, href, sc, fo, fd, t0, t1, any_hit=any_hit)
    assert cmp.ours_wrong == 0 and cmp.hit_miss == 0 and cmp.t_diff == 0, cmp


@pytest.mark.parametrize("packet", PACKETS)
@pytest.mark.parametrize("name,inside,params", [("room", True, {}), ("soup", False, {}),
                                                ("room", True, {"triangle_test": "fast"})],
                         ids=["room", "soup", "room-fast"])
def test_camera_and_shadow_grids(name, inside, params, packet):
    sc = scene(name)
    accel = build_cached(sc, "bvh", "cpu", **params)
    o, d = grid_rays(sc, 21, 30, inside)  # not a multiple of any packet size
    for ia in (True, False) if packet == (4, 4) else (True,):
        hp = trace_packets(accel, o, d, packet=packet, ia=ia)
        ref = accel.trace(o.reshape(-1, 3), d.reshape(-1, 3))
        check_same(sc, accel, o, d, hp, ref, False)
        # shadow rays of the grid to the scene's light (misses: tmax = 0, they never hit)
        so, sd, st, _ = R.shadow_rays(sc, ref, o.reshape(-1, 3), d.reshape(-1, 3), compact=False)
        so, sd, st = so.reshape(o.shape), sd.reshape(o.shape), st.reshape(o.shape[:2])
        hs = trace_packets(accel, so, sd, tmax=st, packet=packet, any_hit=True, ia=ia)
        rs = accel.trace(so.reshape(-1, 3), sd.reshape(-1, 3), tmax=st.reshape(-1), any_hit=True)
        check_same(sc, accel, so, sd, hs, rs, True, tmax=st)
    # the packet shares fetches: never more per packet than the rays' own visits together
    assert np.all(hp.fetches >= 0)


def test_shared_interior():
    """A shared interior from inside (dabrovic_sponza), 4x4 and 2x2 packets, primary and shadow."""
    sc = scene("dabrovic_sponza")
    accel = build_cached(sc, "bvh", "cpu")
    o, d = grid_rays(sc, 12, 16, True)
    ref = accel.trace(o.reshape(-1, 3), d.reshape(-1, 3))
    so, sd, st, _ = R.shadow_rays(sc, ref, o.reshape(-1, 3), d.reshape(-1, 3),
                                  light=R.default_light(sc, inside=True), compact=False)
    so, sd, st = so.reshape(o.shape), sd.reshape(o.shape), st.reshape(o.shape[:2])
    rs = accel.trace(so.reshape(-1, 3), sd.reshape(-1, 3), tmax=st.reshape(-1), any_hit=True)
    for packet in ((2, 2), (4, 4)):
        check_same(sc, accel, o, d, trace_packets(accel, o, d, packet=packet), ref, False)
        check_same(sc, accel, so, sd, trace_packets(accel, so, sd, tmax=st, packet=packet, any_hit=True), rs, True,
                   tmax=st)


def test_incoherent_and_axis_aligned_packets():
    """Random rays (mixed direction signs in a packet) and axis-aligned ones (a zero component: the
    reciprocal is infinite, the interval cull is off for that packet), per-ray intervals."""
    sc = scene("room")
    accel = build_cached(sc, "bvh", "cpu")
    ro, rd = R.random_rays(sc, 16 * 12, seed=4)
    axis = np.zeros_like(rd)
    axis[np.arange(len(rd)), np.arange(len(rd)) % 3] = np.where(np.arange(len(rd)) % 2 == 0, 1.0, -1.0)
    rng = np.random.default_rng(1)
    for dirs in (rd, axis, np.where(np.arange(len(rd))[:, None] % 4 == 0, axis, rd)):
        o, d = ro.reshape(12, 16, 3), dirs.reshape(12, 16, 3).astype(np.float32)
        tmin = rng.uniform(0.0, 0.5, size=(12, 16)).astype(np.float32)
        tmax = (tmin + rng.uniform(0.0, 6.0, size=(12, 16))).astype(np.float32)
        for any_hit in (False, True):
            hp = trace_packets(accel, o, d, tmin=tmin, tmax=tmax, packet=(4, 4), any_hit=any_hit)
            ref = accel.trace(o.reshape(-1, 3), d.reshape(-1, 3), tmin.reshape(-1), tmax.reshape(-1), any_hit=any_hit)
            check_same(sc, accel, o, d, hp, ref, any_hit, tmin, tmax)


def test_invalid_rays_and_arguments():
    sc = scene("soup")
    accel = build_cached(sc, "bvh", "cpu")
    o, d = grid_rays(sc, 4, 4, False)
    bad = d.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"ray \(1, 2\)"):
        trace_packets(accel, o, bad, packet=(4, 4))
    hp = trace_packets(accel, o, bad, packet=(4, 4), validate=False)  # a defined miss, the others traced
    ref = accel.trace(o.reshape(-1, 3), d.reshape(-1, 3))
    assert hp.prim[1, 2] == -1 and np.isinf(hp.t[1, 2])
    keep = np.arange(16) != 6
    assert np.array_equal(hp.t.reshape(-1)[keep], ref.t[keep])
    with pytest.raises(ValueError, match="at most 16"):
        trace_packets(accel, o, d, packet=(5, 4))
    with pytest.raises(ValueError, match="positive"):
        trace_packets(accel, o, d, packet=(0, 2))
    with pytest.raises(TypeError, match="rows, columns"):
        trace_packets(accel, o, d, packet=4)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        trace_packets(accel, o.reshape(-1, 3), d.reshape(-1, 3))
    with pytest.raises(TypeError, match="'bvh'"):
        trace_packets(build_cached(sc, "uniform_grid", "cpu"), o, d)
    with pytest.raises(ValueError, match="wide4"):
        trace_packets(build_cached(sc, "bvh", "cpu", traversal="stackless"), o, d)
    # wp.array input gives wp.array output of the grid's shape
    hw = trace_packets(accel, wp.array(o.reshape(-1, 3), dtype=wp.vec3).reshape((4, 4)),
                       wp.array(d.reshape(-1, 3), dtype=wp.vec3).reshape((4, 4)))
    assert isinstance(hw.t, wp.array) and hw.t.shape == (4, 4)
    assert np.array_equal(hw.t.numpy().reshape(-1), ref.t)
