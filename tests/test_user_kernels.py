"""The in-kernel queries, called from a user's own kernel compiled with Warp's default module options
(fuse_fp=True, i.e. FMA contraction allowed): still watertight, and identical to accel.trace."""

import numpy as np
import pytest

from warp_accel.scenes.procedural import make_scene

from conftest import ALL_KINDS, assert_user_kernel_matches_trace, build_cached, run_user_kernel, user_trace_kernel


def test_user_kernel_has_warp_default_options():
    accel = build_cached(make_scene("sphere", seed=3), "bvh")
    assert user_trace_kernel(accel.handle_type, *accel.query_funcs()).module.options.get("fuse_fp", True)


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
    t, prim, occ = run_user_kernel(accel, o, d)
    if kind != "warp_mesh":
        assert int((prim < 0).sum()) == 0, f"{kind}: rays escaped the closed sphere in a user kernel"
        assert occ.all()
    # and the same answers as the library's own trace (compiled with fuse_fp off)
    ref = accel.trace(o, d)
    if kind == "warp_mesh":
        np.testing.assert_array_equal(prim >= 0, ref.prim >= 0)
    else:
        np.testing.assert_array_equal(t, ref.t)


@pytest.mark.parametrize("kind,params", [("bvh", {"traversal": "stackless"}), ("bvh", {"traversal": "heap"}),
                                         ("bvh", {"traversal": "ordered", "any_traversal": "stackless"}),
                                         ("bvh", {"bounding_volume": "sphere"}), ("bvh", {"bounding_volume": "obb"}),
                                         ("kdtree", {"traversal": "restart"}),
                                         ("uniform_grid", {"distance_field": True})])
def test_user_kernel_gets_the_built_variant(kind, params):
    """query_funcs follow the build's parameters (not the kind's default traversal): a user kernel
    calling them runs the same code as accel.trace, so its answers are bit-identical to it."""
    sphere = make_scene("sphere", seed=3)
    accel = build_cached(sphere, kind, **params)
    assert accel.query_funcs() != build_cached(sphere, kind).query_funcs()
    rng = np.random.default_rng(7)
    o = (rng.random((2000, 3)) * 2.0 - 1.0).astype(np.float32) * 0.5
    d = rng.normal(size=(2000, 3)).astype(np.float32) * np.float32(1e-3)  # short directions: rescaled
    ref = assert_user_kernel_matches_trace(accel, o, d)
    assert (ref.prim >= 0).mean() > 0.9  # origins inside the closed sphere
