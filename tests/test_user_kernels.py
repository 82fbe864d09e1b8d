"""The in-kernel queries, called from a user's own kernel compiled with Warp's default module options
(fuse_fp=True, i.e. FMA contraction allowed): still watertight, and identical to accel.trace."""

import numpy as np
import pytest
import warp as wp

from warp_accel.scenes.procedural import make_scene

from conftest import ALL_KINDS, build_cached

_kernels = {}


def user_kernel(accel):
    """What a user writes: a kernel of their own module (default options) calling the structure's
    closest-hit and any-hit @wp.func on its handle."""
    closest, anyhit = accel.query_funcs()
    key = (accel.handle_type, closest, anyhit)
    if key not in _kernels:
        handle_type = accel.handle_type

        @wp.kernel(module="unique")
        def shade(h: handle_type, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3),
                  t: wp.array(dtype=float), prim: wp.array(dtype=int), occluded: wp.array(dtype=int)):
            i = wp.tid()
            r = closest(h, o[i], d[i], 0.0, 1.0e30)
            t[i] = r.t
            prim[i] = r.prim
            a = anyhit(h, o[i], d[i], 0.0, 1.0e30)
            occluded[i] = wp.where(a.prim != -1, 1, 0)

        assert shade.module.options.get("fuse_fp", True), "the user kernel must use Warp's default"
        _kernels[key] = shade
    return _kernels[key]


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_user_kernel_with_default_options_is_watertight(kind):
    """Rays from inside a closed sphere through every vertex and edge midpoint: none escapes."""
    sphere = make_scene("sphere", seed=3)
    accel = build_cached(sphere, kind)
    v = sphere.vertices.astype(np.float64)
    f = sphere.faces
    targets = np.concatenate([v, 0.5 * (v[f[:, 0]] + v[f[:, 1]]), 0.5 * (v[f[:, 1]] + v[f[:, 2]])])
    rng = np.random.default_rng(1)
    c = v.mean(axis=0) + (rng.random(3) - 0.5) * 0.1
    o = np.repeat(c[None], len(targets), 0).astype(np.float32)
    d = (targets - c).astype(np.float32)
    n = len(o)
    t = wp.empty(n, dtype=float)
    prim = wp.empty(n, dtype=int)
    occ = wp.empty(n, dtype=int)
    wp.launch(user_kernel(accel), n, [accel.handle, wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), t, prim, occ])
    if kind != "warp_mesh":
        assert int((prim.numpy() < 0).sum()) == 0, f"{kind}: rays escaped the closed sphere in a user kernel"
        assert occ.numpy().all()
    # and the same answers as the library's own trace (compiled with fuse_fp off)
    ref = accel.trace(o, d)
    if kind == "warp_mesh":
        np.testing.assert_array_equal(prim.numpy() >= 0, ref.prim >= 0)
    else:
        np.testing.assert_array_equal(t.numpy(), ref.t)


@pytest.mark.parametrize("kind,params", [("bvh", {"traversal": "stackless"}), ("bvh", {"traversal": "heap"}),
                                         ("bvh", {"traversal": "ordered", "any_traversal": "stackless"}),
                                         ("bvh", {"bounding_volume": "sphere"}), ("bvh", {"bounding_volume": "obb"}),
                                         ("kdtree", {"traversal": "restart"})])
def test_user_kernel_gets_the_built_variant(kind, params):
    """query_funcs follow the build's parameters (not the kind's default traversal): a user kernel
    calling them runs the same code as accel.trace, so its answers are bit-identical to it."""
    sphere = make_scene("sphere", seed=3)
    accel = build_cached(sphere, kind, **params)
    assert accel.query_funcs() != build_cached(sphere, kind).query_funcs()
    rng = np.random.default_rng(7)
    o = (rng.random((2000, 3)) * 2.0 - 1.0).astype(np.float32) * 0.5
    d = rng.normal(size=(2000, 3)).astype(np.float32) * np.float32(1e-3)  # short directions: rescaled
    t = wp.empty(len(o), dtype=float)
    prim = wp.empty(len(o), dtype=int)
    occ = wp.empty(len(o), dtype=int)
    wp.launch(user_kernel(accel), len(o), [accel.handle, wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), t,
                                           prim, occ])
    ref = accel.trace(o, d, tmax=1.0e30)
    np.testing.assert_array_equal(t.numpy(), ref.t)
    np.testing.assert_array_equal(prim.numpy(), ref.prim)
    assert (ref.prim >= 0).mean() > 0.9  # origins inside the closed sphere
    np.testing.assert_array_equal(occ.numpy(), (accel.trace(o, d, tmax=1.0e30, any_hit=True).prim >= 0).astype(int))
