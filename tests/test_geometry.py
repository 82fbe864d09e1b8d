"""The shared device math of kernels/geometry.py against float64 references."""

import numpy as np
import warp as wp

import warp_accel  # noqa: F401  (initialises warp quietly)
from warp_accel.kernels import geometry as G


@wp.kernel
def slab_kernel(o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3), lo: wp.array(dtype=wp.vec3),
                hi: wp.array(dtype=wp.vec3), tmin: wp.array(dtype=float), tmax: wp.array(dtype=float),
                out: wp.array(dtype=wp.vec2)):
    i = wp.tid()
    out[i] = G.ray_box(G.make_ray(o[i], d[i]), lo[i], hi[i], tmin[i], tmax[i])


def run_slab(o, d, lo, hi, tmin, tmax):
    out = wp.empty(len(o), dtype=wp.vec2)
    wp.launch(slab_kernel, len(o), [wp.array(x, dtype=wp.vec3) for x in (o, d, lo, hi)]
              + [wp.array(tmin, dtype=float), wp.array(tmax, dtype=float), out])
    return out.numpy()


def exact_slab(o, d, lo, hi, tmin, tmax):
    o, d, lo, hi = (x.astype(np.float64) for x in (o, d, lo, hi))
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (lo - o) / d
        tb = (hi - o) / d
    # d == 0: the slab is everything if the origin is inside it, nothing otherwise
    inside = (o >= lo) & (o <= hi)
    zero = d == 0
    tn = np.where(zero, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb))
    tf = np.where(zero, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb))
    t0 = np.maximum(tn.max(axis=1), tmin)
    t1 = np.minimum(tf.min(axis=1), tmax)
    return t0, t1


def test_ray_box_is_conservative():
    """Never misses a box the exact slab test hits (with a margin); never hits one it clearly misses.
    Random, axis-parallel (+-0 and tiny components), origins on faces, flat boxes, finite tmax."""
    rng = np.random.default_rng(5)
    n = 20000
    lo = rng.normal(size=(n, 3)).astype(np.float32)
    hi = lo + np.abs(rng.normal(size=(n, 3))).astype(np.float32)
    flat = rng.random(n) < 0.2
    hi[flat, 1] = lo[flat, 1]  # zero thickness
    o = rng.normal(scale=2.0, size=(n, 3)).astype(np.float32)
    on_face = rng.random(n) < 0.2
    o[on_face, 0] = lo[on_face, 0]
    d = rng.normal(size=(n, 3)).astype(np.float32)
    aim = rng.random(n) < 0.5  # half the rays aimed at the box centre
    d[aim] = (0.5 * (lo + hi) - o)[aim]
    special = rng.random(n) < 0.3
    k = rng.integers(0, 3, n)
    d[special, k[special]] = rng.choice(np.array([0.0, -0.0, 1e-20], np.float32), special.sum())
    tmin = np.zeros(n, np.float32)
    tmax = np.where(rng.random(n) < 0.5, np.inf, rng.random(n) * 4).astype(np.float32)
    ours = run_slab(o, d, lo, hi, tmin, tmax)
    t0, t1 = exact_slab(o, d, lo, hi, tmin, tmax)
    # "clearly misses" is judged on the box widened by the triangle tests' position error, which
    # ray_box adds on purpose (geometry.BOX_SLACK_REL x max |o|)
    e = (2.0**-20 * np.abs(o.astype(np.float64)).max(axis=1))[:, None]
    w0, w1 = exact_slab(o, d, lo - e, hi + e, tmin, tmax)
    slack = 1e-5 * (np.abs(np.nan_to_num(t0, posinf=0, neginf=0)) + np.abs(np.nan_to_num(t1, posinf=0, neginf=0)) + 1)
    exact_hit = t1 - t0 > slack
    exact_miss = w0 - w1 > slack
    our_hit = ours[:, 0] <= ours[:, 1]
    assert np.all(our_hit[exact_hit]), np.flatnonzero(exact_hit & ~our_hit)[:10]
    assert not np.any(our_hit[exact_miss]), np.flatnonzero(exact_miss & our_hit)[:10]
    both = exact_hit & our_hit
    assert np.all(ours[both, 0] <= t0[both] + slack[both]) and np.all(ours[both, 1] >= t1[both] - slack[both])
    assert 0.05 < exact_hit.mean() < 0.95


def test_ray_box_nan_interval_is_empty():
    o = np.zeros((2, 3), np.float32)
    d = np.ones((2, 3), np.float32)
    lo = np.full((2, 3), -1.0, np.float32)
    hi = np.full((2, 3), 1.0, np.float32)
    out = run_slab(o, d, lo, hi, np.array([np.nan, 0.0], np.float32), np.array([1.0, np.nan], np.float32))
    assert np.all(~(out[:, 0] <= out[:, 1]))
