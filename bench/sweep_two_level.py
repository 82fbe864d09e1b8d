"""Sweep of the two-level grid's densities (top_density = lambda1 x leaf_density = lambda2) on two
scenes: build time, memory, single-thread primary-ray MRay/s and its ratio to warp_mesh on the same
rays in the same process (compile and warm-up excluded; min of --repeats timed traces; build time
is the min of --build-repeats builds). Optionally the exact leaf test off, and uniform_grid
builds at similar memory for the build-time comparison.

    python bench/sweep_two_level.py [--width 320 --height 240] [--scenes utah_teapot dabrovic_sponza]
"""

import argparse
import os
import statistics
import sys
import time

import numpy as np
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import warp_accel as wa  # noqa: E402
from warp_accel import rays as R  # noqa: E402

INTERIOR_HINTS = ("sponza", "bathroom", "kitchen", "room")


def trace_times(accels, o, d, t0, t1, out, repeats):
    """Min over repeats of one single-thread trace per structure, alternating between them so a
    load change on the shared machine hits all alike. Returns the times and the last mean cost."""
    best = [np.inf] * len(accels)
    cost = [0.0] * len(accels)
    for a in accels:
        a.trace_device(o, d, t0, t1, False, out, 1)  # warm-up
    for _ in range(repeats):
        for i, a in enumerate(accels):
            t = time.perf_counter()
            a.trace_device(o, d, t0, t1, False, out, 1)
            best[i] = min(best[i], time.perf_counter() - t)
            cost[i] = float(out["cost"].numpy().mean())
    return best, cost


def build_time(scene, kind, repeats, **params):
    times = []
    accel = None
    for _ in range(repeats):
        accel = wa.build(scene, kind, **params)
        times.append(accel.stats["build_seconds"])
    return accel, min(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", nargs="+", default=["utah_teapot", "dabrovic_sponza"])
    ap.add_argument("--top", nargs="+", type=float, default=[1 / 64, 1 / 16, 1 / 4])
    ap.add_argument("--leaf", nargs="+", type=float, default=[0.6, 1.2, 3.0])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--build-repeats", type=int, default=3)
    ap.add_argument("--uniform", nargs="*", type=float, default=[0.5, 1.0, 2.0, 4.0],
                    help="uniform_grid densities to build for the build-time comparison")
    args = ap.parse_args()
    dev = wp.get_device("cpu")
    wa.build(wa.Scene(np.eye(3, dtype=np.float32), [[0, 1, 2]]), "two_level_grid")  # compile
    for name in args.scenes:
        scene = wa.load_scene(os.path.join(wa.scenes_dir(), name + ".ply"))
        inside = any(h in name for h in INTERIOR_HINTS)
        o_np, d_np = R.camera_rays(scene, args.width, args.height, inside=inside)
        n = len(o_np)
        o = wp.array(o_np, dtype=wp.vec3, device=dev)
        d = wp.array(d_np, dtype=wp.vec3, device=dev)
        t0 = wp.zeros(n, dtype=float, device=dev)
        t1 = wp.full(n, np.inf, dtype=float, device=dev)
        out = {k: wp.empty(n, dtype=dt, device=dev) for k, dt in
               (("t", float), ("prim", int), ("u", float), ("v", float), ("cost", int))}
        ref = wa.build(scene, "warp_mesh")
        print(f"\n## {scene.name}: {scene.num_triangles} triangles, {n} primary rays "
              f"({'inside' if inside else 'outside'} view), one thread")
        print("| top_density | leaf_density | exact | top dims | leaves | refs/tri | build ms | memory MiB "
              "(w/o tris) | MRay/s | x warp_mesh | cost/ray |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        rows = [(lt, ll, True) for lt in args.top for ll in args.leaf] + [(1 / 16, 1.2, False)]
        for lt, ll, exact in rows:
            acc, bt = build_time(scene, "two_level_grid", args.build_repeats, top_density=lt, leaf_density=ll,
                                 exact_leaf_test=exact)
            (t_ref, t_acc), (_, cost) = trace_times([ref, acc], o, d, t0, t1, out, args.repeats)
            st = acc.stats
            mem = st["memory_bytes"] / 2**20
            mem_nt = (st["memory_bytes"] - st["memory_breakdown"]["triangles"]) / 2**20
            print(f"| {lt:.4g} | {ll:.3g} | {'on' if exact else 'off'} | {'x'.join(map(str, st['top_dims']))} | "
                  f"{st['leaves']} | {st['refs_per_triangle']:.2f} | {1e3 * bt:.1f} | {mem:.2f} ({mem_nt:.2f}) | "
                  f"{n / t_acc / 1e6:.3f} | {t_ref / t_acc:.2f} | {cost:.1f} |", flush=True)
        if "uniform_grid" in wa.kinds() and args.uniform:
            print(f"\nuniform_grid on {scene.name} (build-time comparison)")
            print("| density | dims | build ms | memory MiB (w/o tris) | MRay/s | x warp_mesh |")
            print("|---|---|---|---|---|---|")
            for dens in args.uniform:
                acc, bt = build_time(scene, "uniform_grid", args.build_repeats, density=dens)
                (t_ref, t_acc), _ = trace_times([ref, acc], o, d, t0, t1, out, args.repeats)
                st = acc.stats
                tri = st.get("memory_breakdown", {}).get("triangles", 36 * scene.num_triangles)
                dims = st.get("dims", st.get("resolution", "?"))
                dims = "x".join(map(str, dims)) if isinstance(dims, (tuple, list)) else dims
                print(f"| {dens:.3g} | {dims} | {1e3 * bt:.1f} | {st['memory_bytes'] / 2**20:.2f} "
                      f"({(st['memory_bytes'] - tri) / 2**20:.2f}) | {n / t_acc / 1e6:.3f} | {t_ref / t_acc:.2f} |",
                      flush=True)


if __name__ == "__main__":
    main()
