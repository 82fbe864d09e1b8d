import os

import numpy as np
import pytest
import warp as wp

# the test session's own choice (the library changes no Warp setting): no greeting, no module lines
wp.config.log_level = wp.LOG_WARNING

import warp_accel as wa  # noqa: E402

# Kinds judged by the hard-case suite; warp_mesh is the reference itself and is judged separately.
ALL_KINDS = wa.kinds()
STRUCTURE_KINDS = [k for k in ALL_KINDS if k not in ("warp_mesh",)]


def cuda_available():
    return wp.get_cuda_device_count() > 0


DEVICES = ["cpu"] + (["cuda:0"] if cuda_available() else [])

_build_cache = {}


def build_cached(scene, kind, device="cpu", **params):
    """Builds are deterministic; share them between tests of one session."""
    key = (id(scene), kind, device, tuple(sorted(params.items())))
    if key not in _build_cache:
        _build_cache[key] = (scene, wa.build(scene, kind, device=device, **params))
    return _build_cache[key][1]


def check_against(scene, kind, origins, directions, tmin=0.0, tmax=np.inf, any_hit=False, ref_kind="brute_force",
                  device="cpu", oracle_all=False, **params):
    """Traces with `kind` and the reference; returns the Comparison (oracle-adjudicated)."""
    accel = build_cached(scene, kind, device, **params)
    ref = build_cached(scene, ref_kind, device)
    hits = accel.trace(origins, directions, tmin, tmax, any_hit=any_hit)
    ref_hits = ref.trace(origins, directions, tmin, tmax, any_hit=any_hit)
    return wa.compare(hits, ref_hits, scene, origins, directions, tmin, tmax, any_hit=any_hit, oracle_all=oracle_all), hits


def shared_scene_paths():
    d = wa.scenes_dir()
    if not os.path.isdir(d):
        return []
    return sorted(os.path.join(d, f) for f in os.listdir(d) if f.endswith(".ply"))


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


def kind_variants(kinds=None, fast=True):
    """pytest params (kind, params) for every structure kind and every variant it declares, plus the
    fast triangle test; ids are kind-variant."""
    out = []
    for k in kinds or STRUCTURE_KINDS:
        cls = wa.accel._REGISTRY[k]
        for name, params in cls.variants():
            out.append(pytest.param(k, dict(params), id=f"{k}-{name}"))
        if fast:
            out.append(pytest.param(k, {"triangle_test": "fast"}, id=f"{k}-fast"))
    return out


def trace_pair(scene, kind, params, origins, directions, tmin=0.0, tmax=np.inf, any_hit=False, accel=None):
    """(hits of kind/params, hits of brute force with the same triangle test) on the same rays; ``accel``:
    a structure already made for ``scene`` (e.g. refitted to it) instead of a build."""
    accel = accel if accel is not None else build_cached(scene, kind, "cpu", **params)
    ref = build_cached(scene, "brute_force", "cpu", triangle_test=params.get("triangle_test", "watertight"))
    hits = accel.trace(origins, directions, tmin, tmax, any_hit=any_hit)
    assert hits.capped == 0, f"{kind} {params}: {hits.capped} rays reached a traversal step cap"
    return hits, ref.trace(origins, directions, tmin, tmax, any_hit=any_hit)


def outside_own_box(scene, o, d, t, prim):
    """True where the hit point o + t d (float64) lies outside the hit triangle's bounding box widened
    by the triangle tests' own position error (geometry.BOX_SLACK_REL of the magnitudes): grazing rays
    whose plane-equation t is ill-conditioned. No box-based structure can be asked to find those."""
    out = np.zeros(len(t), bool)
    h = (prim >= 0) & np.isfinite(t)
    if not h.any():
        return out
    tv = scene.tri_vertices[prim[h]].astype(np.float64)
    p = np.asarray(o, np.float64)[h] + t[h, None].astype(np.float64) * np.asarray(d, np.float64)[h]
    mag = np.abs(np.asarray(o, np.float64)[h]).max(axis=1) + np.abs(tv).max(axis=(1, 2))
    slack = 2.0**-20 * mag
    lo = tv.min(axis=1) - slack[:, None]
    hi = tv.max(axis=1) + slack[:, None]
    out[h] = np.any((p < lo) | (p > hi), axis=1)
    return out


def assert_finds_what_its_test_finds(scene, kind, params, origins, directions, tmin=0.0, tmax=np.inf, any_hit=None,
                                     label="", accel=None):
    """A structure must return exactly what brute force with the same triangle test returns: the same
    hit/miss per ray and, for closest hits, the same t (same test, same inputs: bit-identical; a
    different prim only as a tie at that t). Two excuses: rays where the float64 oracle confirms that
    brute force itself is wrong, and closest hits whose point lies outside the hit triangle's own
    (slack-widened) box, so that no box can contain it (grazing rays with an ill-conditioned t).
    Where brute force is not wrong, the structure must not be oracle-confirmed wrong either. Checks closest-hit and any-hit unless any_hit is given; returns the closest Hits."""
    result = None
    n = len(origins)
    for ah in ((False, True) if any_hit is None else (any_hit,)):
        hits, ref = trace_pair(scene, kind, params, origins, directions, tmin, tmax, ah, accel=accel)
        differ = hits.hit != ref.hit
        if not ah:
            t_differ = hits.hit & ref.hit & (hits.t != ref.t)
            if params.get("triangle_test") == "fast":
                # float32 Moller-Trumbore: two triangles through one point report t differing by the
                # test's own rounding, so a structure may pick the other one; allow that much
                o64 = np.abs(np.asarray(origins, np.float64)).max(axis=-1)
                dmax = np.abs(np.asarray(directions, np.float64)).max(axis=-1)
                with np.errstate(invalid="ignore"):
                    tol = 2.0**-16 * (o64 / dmax + np.abs(ref.t.astype(np.float64)))
                    t_differ &= ~(np.abs(hits.t.astype(np.float64) - ref.t) <= tol)
            differ |= t_differ
            result = hits
        idx = np.flatnonzero(differ)
        if len(idx) == 0:
            continue
        sub = lambda h: type(h)(*(getattr(h, f)[idx] for f in ("t", "prim", "u", "v", "cost")))  # noqa: E731
        t0 = np.broadcast_to(np.asarray(tmin, np.float32), (n,))[idx]
        t1 = np.broadcast_to(np.asarray(tmax, np.float32), (n,))[idx]
        o = np.asarray(origins)[idx]
        d = np.asarray(directions)[idx]
        cmp = wa.compare(sub(hits), sub(ref), scene, o, d, t0, t1, any_hit=ah, oracle_all=True)
        ref_wrong = set(cmp.ref_wrong_rays)
        outside = outside_own_box(scene, o, d, ref.t[idx], ref.prim[idx]) if not ah else np.zeros(len(idx), bool)
        what = f"{kind} {params} {'any-hit' if ah else 'closest'} {label}"
        wrong = [j for j in cmp.ours_wrong_rays if j not in ref_wrong]
        assert not wrong, f"{what}: oracle-confirmed errors on rays {idx[wrong[:8]].tolist()}"
        unexcused = [j for j in range(len(idx)) if j not in ref_wrong and not outside[j]]
        if unexcused:
            i = idx[unexcused[0]]
            raise AssertionError(f"{what}: {len(unexcused)} rays differ from what the triangle test finds, e.g. "
                                 f"ray {i}: t={hits.t[i]!r} prim={hits.prim[i]} vs t={ref.t[i]!r} prim={ref.prim[i]}; "
                                 f"rays {idx[unexcused[:8]].tolist()}")
    return result


# ------------------------------------------------------------------------ shared by the grid tests
from warp_accel.kernels.geometry import grid_plane  # noqa: E402
from warp_accel.scenes.procedural import box_mesh  # noqa: E402


@pytest.fixture(scope="module")
def plane_scene():
    """A closed tessellated box around a small triangle soup: walls lie in cell planes of coarse grids."""
    rng = np.random.default_rng(19)
    bv, bf = box_mesh([0, 0, 0], [4, 4, 4], res=(4, 4, 4), inward=True)
    c = 0.5 + 3.0 * rng.random((60, 1, 3))
    tv = (c + (rng.random((60, 3, 3)) - 0.5) * 0.8).reshape(-1, 3)
    v = np.concatenate([bv, tv])
    f = np.concatenate([bf, len(bv) + np.arange(len(tv)).reshape(-1, 3)])
    return wa.Scene(v.astype(np.float32), f.astype(np.int32), name="box_and_soup")


@wp.kernel(module="unique", module_options={"fuse_fp": False})
def _grid_planes_kernel(origin: float, size: float, idx: wp.array(dtype=int), out: wp.array(dtype=float)):
    i = wp.tid()
    out[i] = grid_plane(origin, size, idx[i])


def warp_grid_planes(origin, size, idx):
    """geometry.grid_plane evaluated by a Warp kernel without FMA contraction (as in the trace kernel)."""
    idx = np.asarray(idx, np.int32)
    out = wp.empty(len(idx), dtype=float)
    wp.launch(_grid_planes_kernel, len(idx), [float(origin), float(size), wp.array(idx, dtype=int), out])
    return out.numpy()


# ---------------------------------------------------------------------------- shared ray helpers
def random_dirs(rng, n):
    """n unit directions, uniform on the sphere (float32)."""
    d = rng.normal(size=(n, 3))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def unit(d):
    """Rows of d normalised in float64, returned as float32."""
    d = np.asarray(d, np.float64)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def box_points(scene, rng, n, grow=0.0, min_extent=0.0):
    """n points uniform in the scene box grown by ``grow`` of its extent per side (each extent at least
    min_extent, so flat scenes get a thickness)."""
    lo, hi = scene.bounds
    ext = np.maximum(hi - lo, min_extent)
    return (lo - grow * ext + rng.random((n, 3)) * ext * (1 + 2 * grow)).astype(np.float32)


def random_box_rays(scene, rng, n, grow=0.0, min_extent=0.0):
    """(o, d): n rays from box_points(scene, rng, n, grow, min_extent) in random_dirs directions."""
    o = box_points(scene, rng, n, grow, min_extent)
    return o, random_dirs(rng, n)


def aimed_and_random_rays(scene, rng, n, min_extent=0.0):
    """(o, d): n rays from points of the scene box grown by half its extent per side; about half aimed
    at a point inside the box (so that degenerate scenes still get hits), the rest in random
    directions. d is not normalised."""
    o = box_points(scene, rng, n, grow=0.5, min_extent=min_extent)
    target = box_points(scene, rng, n, grow=0.0, min_extent=min_extent)
    d = np.where(rng.random((n, 1)) < 0.5, target - o, random_dirs(rng, n)).astype(np.float32)
    return o, d


def signed_zero_dirs(off_axis=None):
    """float32 directions whose zero components are +0.0 and -0.0 (the sign decides 1/d = +-inf in the
    slab tests): for each axis a and sign s, s along a with both other components +0.0 or both -0.0;
    with ``off_axis`` (a 3-vector) also s * off_axis with component a replaced by +0.0 or -0.0
    (parallel to one slab only)."""
    dirs = []
    for a in range(3):
        for s in (1.0, -1.0):
            for z in (0.0, -0.0):
                along = [z, z, z]
                along[a] = s
                dirs.append(along)
                if off_axis is not None:
                    across = [s * c for c in off_axis]
                    across[a] = z
                    dirs.append(across)
    return np.array(dirs, np.float32)


def every_origin_every_dir(origins, dirs):
    """(o, d): one ray from each origin in each direction, origin-major."""
    return np.repeat(origins, len(dirs), 0), np.tile(dirs, (len(origins), 1))


def soup_scene(n=40, size=0.4, seed=0):
    """n random triangles of about ``size`` around centres in the unit cube."""
    rng = np.random.default_rng(seed)
    c = rng.random((n, 1, 3))
    v = (c + (rng.random((n, 3, 3)) - 0.5) * size).reshape(-1, 3)
    return wa.Scene(v.astype(np.float32), np.arange(3 * n).reshape(-1, 3))


_user_kernels = {}


def user_trace_kernel(handle_type, closest, anyhit):
    """What a user writes: a kernel of their own module (Warp's default options) calling a structure's
    closest-hit and any-hit @wp.func on its handle: (h, o, d, tmax, t, prim, occluded), interval
    [0, tmax) per ray."""
    key = (handle_type, closest, anyhit)
    if key not in _user_kernels:

        @wp.kernel(module="unique")
        def shade(h: handle_type, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3), tmax: float,
                  t: wp.array(dtype=float), prim: wp.array(dtype=int), occluded: wp.array(dtype=int)):
            i = wp.tid()
            r = closest(h, o[i], d[i], 0.0, tmax)
            t[i] = r.t
            prim[i] = r.prim
            a = anyhit(h, o[i], d[i], 0.0, tmax)
            occluded[i] = wp.where(a.prim != -1, 1, 0)

        _user_kernels[key] = shade
    return _user_kernels[key]


def run_user_kernel(accel, o, d, closest=None, anyhit=None, tmax=1.0e30):
    """(t, prim, occluded) numpy from user_trace_kernel on accel's handle; the funcs default to
    accel.query_funcs()."""
    if closest is None:
        closest, anyhit = accel.query_funcs()
    n = len(o)
    t, prim, occ = wp.empty(n, dtype=float), wp.empty(n, dtype=int), wp.empty(n, dtype=int)
    wp.launch(user_trace_kernel(accel.handle_type, closest, anyhit), n,
              [accel.handle, wp.array(o, dtype=wp.vec3), wp.array(d, dtype=wp.vec3), float(tmax), t, prim, occ])
    return t.numpy(), prim.numpy(), occ.numpy()


def assert_user_kernel_matches_trace(accel, o, d, closest=None, anyhit=None):
    """A user kernel's closest and any-hit answers are bit-identical to accel.trace's; returns trace's
    closest-hit result."""
    t, prim, occ = run_user_kernel(accel, o, d, closest, anyhit)
    ref = accel.trace(o, d, tmax=1.0e30)
    np.testing.assert_array_equal(t, ref.t)
    np.testing.assert_array_equal(prim, ref.prim)
    np.testing.assert_array_equal(occ, (accel.trace(o, d, tmax=1.0e30, any_hit=True).prim >= 0).astype(int))
    return ref
