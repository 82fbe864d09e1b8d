"""Sweep of the two-level grid's densities (top_density = lambda1 x leaf_density = lambda2) on two
scenes: build time, memory, single-thread primary-ray MRay/s and its ratio to warp_mesh on the same
rays in the same process (compile and warm-up excluded). Each trace time is the min of --repeats
traces alternated with warp_mesh's; the whole sweep runs --passes times (the machine is shared):
build ms is the min over passes, MRay/s and the ratio the median. Also the exact leaf test off,
and uniform_grid at several densities for the build time at similar memory.

    python bench/sweep_two_level.py [--width 320 --height 240] [--scenes utah_teapot dabrovic_sponza]
"""

import argparse
import os
import statistics
import sys
import time

import numpy as np
import warp as wp

# the script's own choice (the library changes no Warp setting): no per-module load lines
wp.config.log_level = wp.LOG_WARNING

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


def build_once(scene, kind, **params):
    accel = wa.build(scene, kind, **params)
    return accel, accel.stats["build_seconds"]


def fmt_dims(st):
    dims = st.get("top_dims", st.get("resolution", "?"))
    return "x".join(map(str, dims)) if isinstance(dims, (tuple, list)) else str(dims)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", nargs="+", default=["utah_teapot", "dabrovic_sponza"])
    ap.add_argument("--top", nargs="+", type=float, default=[1 / 64, 1 / 16, 1 / 4])
    ap.add_argument("--leaf", nargs="+", type=float, default=[0.6, 1.2, 3.0])
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--repeats", type=int, default=5, help="timed traces per structure and pass")
    ap.add_argument("--passes", type=int, default=3,
                    help="the whole sweep is run this often; build ms = min, speed = median over passes")
    ap.add_argument("--uniform", nargs="*", type=float, default=[0.5, 1.0, 2.0, 4.0],
                    help="uniform_grid densities, for the build time at similar memory")
    args = ap.parse_args()
    dev = wp.get_device("cpu")
    wa.build(wa.Scene(np.eye(3, dtype=np.float32), [[0, 1, 2]]), "two_level_grid")  # compile
    configs = [("two_level_grid", dict(top_density=lt, leaf_density=ll, exact_leaf_test=True))
               for lt in args.top for ll in args.leaf]
    configs.append(("two_level_grid", dict(top_density=1 / 16, leaf_density=1.2, exact_leaf_test=False)))
    if "uniform_grid" in wa.kinds():
        configs += [("uniform_grid", dict(density=dens)) for dens in args.uniform]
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
        res = [dict(build=[], mray=[], ratio=[], ref=[]) for _ in configs]
        for _ in range(args.passes):
            for i, (kind, params) in enumerate(configs):
                acc, bt = build_once(scene, kind, **params)
                (t_ref, t_acc), (_, cost) = trace_times([ref, acc], o, d, t0, t1, out, args.repeats)
                r = res[i]
                r["build"].append(bt)
                r["mray"].append(n / t_acc / 1e6)
                r["ref"].append(n / t_ref / 1e6)
                r["ratio"].append(t_ref / t_acc)
                r["stats"], r["cost"] = acc.stats, cost
        print(f"\n## {scene.name}: {scene.num_triangles} triangles, {n} primary rays "
              f"({'inside' if inside else 'outside'} view), one thread; warp_mesh "
              f"{statistics.median(sum((r['ref'] for r in res), [])):.3f} MRay/s (median)")
        print("| kind | params | dims | leaves | refs/tri | build ms | memory MiB (w/o tris) | MRay/s | "
              "x warp_mesh | cost/ray |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for (kind, params), r in zip(configs, res):
            st = r["stats"]
            tri = st.get("memory_breakdown", {}).get("triangles", 36 * scene.num_triangles)
            if kind == "two_level_grid":
                label = (f"λ1={params['top_density']:.4g} λ2={params['leaf_density']:.3g}"
                         + ("" if params["exact_leaf_test"] else " exact off"))
            else:
                label = f"density={params['density']:.3g}"
            print(f"| {kind} | {label} | {fmt_dims(st)} | {st.get('leaves', '-')} | {st['refs_per_triangle']:.2f} | "
                  f"{1e3 * min(r['build']):.1f} | {st['memory_bytes'] / 2**20:.2f} "
                  f"({(st['memory_bytes'] - tri) / 2**20:.2f}) | {statistics.median(r['mray']):.3f} | "
                  f"{statistics.median(r['ratio']):.2f} | {r['cost']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
