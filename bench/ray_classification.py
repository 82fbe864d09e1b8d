"""Benchmark of 5D ray classification (Arvo & Kirk 1987) against per-ray BVH traversal on diffuse
batches, one host thread.

    python bench/ray_classification.py                          # bathroom, bunny, sibenik
    python bench/ray_classification.py --scenes stanford_bunny --views 1 --width 96 --height 72 --out out/rc.json

Per scene, the default BVH build; per seeded view (bench/benchmark.py's interior / orbit views, same
seeds): the camera grid's primary hits (the BVH's) and their cosine diffuse bounces
(rays.diffuse_rays, the view's seed, as the main benchmark's diffuse set). Methods on the same
device arrays: ``accel.trace_device`` (the per-ray 4-wide traversal) and
``ray_classification.classify_and_trace_device`` per --settings entry (origin cells per axis R,
(u, v) cells per face axis D, max candidates per cell); its time includes the classification
(sort, beams, candidate lists), which is also shown alone. Correctness on every ray: closest t bit
for bit and hit decisions against the BVH. Timing: after a warm-up, the median of --repeats, the
methods interleaved in each repeat."""

import os
import sys

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import benchmark as B  # noqa: E402  (the views and scene resolution of the main benchmark)
import warp_accel as wa  # noqa: E402
from packets import INTERIORS, dev_vec3, geomean, out_arrays, run_interleaved  # noqa: E402
from warp_accel import rays as R  # noqa: E402
from warp_accel import ray_classification as RC  # noqa: E402

DEFAULT_SCENES = ["contemporary_bathroom", "stanford_bunny", "sibenik"]
DEFAULT_SETTINGS = ["4,4,2048", "8,8,256", "12,8,128"]


def parse_setting(s):
    r, d, c = (int(x) for x in s.split(","))
    return r, d, c


def bench_view(sc, accel, eye, target, seed, args, dev):
    H, W = args.height, args.width
    o, d = R.camera_rays(sc, W, H, eye=eye, target=target, up=B.UP, fov=B.FOV, device=dev)
    prim = accel.trace(o, d, threads=1)
    do, dd, _ = R.diffuse_rays(sc, prim, o, d, seed=seed, device=dev)
    n = len(do)
    res = {"primary_rays": H * W, "rays": n}
    if n == 0:
        return res
    go, gd = dev_vec3(do, dev), dev_vec3(dd, dev)
    ref_out = out_arrays(n, dev)
    methods = {"bvh": lambda: accel.trace_device(go, gd, 0.0, np.inf, False, ref_out, threads=1)}
    outs, stats = {}, {}
    for s in args.settings:
        r, dr, cap = parse_setting(s)
        outs[s] = out_arrays(n, dev)

        def run(s=s, r=r, dr=dr, cap=cap):
            stats[s] = RC.classify_and_trace_device(accel, go, gd, 0.0, np.inf, False, outs[s], resolution=r,
                                                    direction_resolution=dr, max_candidates=cap, threads=1)[0]
        methods[s] = run
    secs = run_interleaved(methods, args.repeats)
    ref = {k: a.numpy() for k, a in ref_out.items()}
    res["bvh"] = {"seconds": secs["bvh"], "mrays": n / secs["bvh"] / 1e6,
                  "visits_per_ray": float((ref["cost"] - ref["tests"]).mean()),
                  "tests_per_ray": float(ref["tests"].mean())}
    for s in args.settings:
        a = {k: v.numpy() for k, v in outs[s].items()}
        st = stats[s]
        res[s] = {"seconds": secs[s], "mrays": n / secs[s] / 1e6, "speedup_vs_bvh": secs["bvh"] / secs[s],
                  "classify_seconds": st["classify_seconds"], "trace_seconds": st["trace_seconds"],
                  "tests_per_ray": float(a["tests"].mean()),
                  "hit_decision_mismatches": int(((a["prim"] >= 0) != (ref["prim"] >= 0)).sum()),
                  "t_mismatches": int((a["t"].view(np.uint32) != ref["t"].view(np.uint32)).sum()),
                  **{k: st[k] for k in ("cells", "rays_per_cell_mean", "rays_per_cell_max", "candidates_per_cell_mean",
                                        "candidates_per_cell_max", "cells_fallback", "fallback_rays", "fallback_share",
                                        "references", "memory_bytes", "pass_seconds")}}
    return res


def bench_scene(spec, args, dev):
    sc = B.resolve_scene(spec)
    inside = sc.name in INTERIORS or os.path.splitext(os.path.basename(spec))[0] in INTERIORS
    accel = wa.build(sc, "bvh", device=dev)
    out = {"scene": os.path.splitext(sc.name)[0], "triangles": sc.num_triangles, "inside": inside,
           "bvh_memory_bytes": accel.stats["memory_bytes"], "views": []}
    for i in range(args.views):
        vs = B.view_seed(args.seed, i)
        rng = np.random.default_rng(vs)
        if inside:
            eye, target, _ = B.interior_view(sc, rng, accel)
        else:
            eye, target, _ = B.orbit_view(sc, rng, args.width / args.height)
        v = bench_view(sc, accel, eye, target, vs, args, dev)
        v["eye"], v["target"] = [float(x) for x in eye], [float(x) for x in target]
        out["views"].append(v)
        B.log(f"{sc.name} view {i}: {v['rays']} diffuse rays, " + ", ".join(
            f"{s} x{v[s]['speedup_vs_bvh']:.2f}" for s in args.settings if s in v))
    return out


def markdown(result):
    lines = ["| scene | rays | method | MRay/s | × BVH | classify % | tests / ray | cells | rays / cell | "
             "candidates / cell (max) | fallback rays | MiB | mismatches |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for sc in result["scenes"]:
        views = [v for v in sc["views"] if v["rays"]]
        if not views:
            continue
        n = sum(v["rays"] for v in views)
        secs = sum(v["bvh"]["seconds"] for v in views)
        tests = np.mean([v["bvh"]["tests_per_ray"] for v in views])
        lines.append(f"| {sc['scene']} | {n:,} | BVH per-ray | {n / secs / 1e6:.3f} | 1 |  | {tests:.1f} |  |  |  |  | "
                     f"{sc['bvh_memory_bytes'] / 2**20:.1f} | 0 |")
        for s in [k for k in views[0] if "," in k]:  # the R,D,cap settings, in run order
            vs = [v[s] for v in views]
            secs = sum(x["seconds"] for x in vs)
            cls = sum(x["classify_seconds"] for x in vs) / sum(x["classify_seconds"] + x["trace_seconds"] for x in vs)
            tests = sum(x["tests_per_ray"] * v["rays"] for x, v in zip(vs, views)) / n
            cells = sum(x["cells"] for x in vs)
            cand = sum(x["candidates_per_cell_mean"] * (x["cells"] - x["cells_fallback"]) for x in vs) / max(
                1, sum(x["cells"] - x["cells_fallback"] for x in vs))
            cmax = max(x["candidates_per_cell_max"] for x in vs)
            fb = sum(x["fallback_rays"] for x in vs) / n
            mem = max(x["memory_bytes"] for x in vs)
            mm = sum(x["hit_decision_mismatches"] + x["t_mismatches"] for x in vs)
            lines.append(f"| {sc['scene']} | {n:,} | {s} | {n / secs / 1e6:.3f} | "
                         f"{geomean([x['speedup_vs_bvh'] for x in vs]):.2f} | {100 * cls:.0f} | {tests:.1f} | "
                         f"{cells:,} | {n / cells:.1f} | {cand:.0f} ({cmax}) | {100 * fb:.1f} % | "
                         f"{mem / 2**20:.1f} | {mm} |")
    return B.view_bench_markdown(
        result, f"diffuse bounces of {result['width']}x{result['height']} camera hits", lines,
        remarks="Method R,D,cap: R^3 origin cells, D x D (u, v) cells per cube face, at most cap candidates per "
                "cell; its MRay/s includes the classification, whose share is shown; tests / ray include the "
                "fallback rays' BVH tests; MiB: the BVH's on its row, the batch's classification arrays (exact; "
                "the BVH is shared) on the others; mismatches: t bits or hit decisions differing from the BVH's.")


def main(argv=None):
    ap = B.view_bench_parser(__doc__, DEFAULT_SCENES)
    ap.add_argument("--settings", nargs="+", default=DEFAULT_SETTINGS,
                    help="R,D,max_candidates per classification run")
    args = ap.parse_args(argv)
    for s in args.settings:
        parse_setting(s)  # a malformed setting fails before any scene is loaded
    return B.run_view_bench("ray_classification.py", argv, args, bench_scene, markdown, kernels=RC._kernels())


if __name__ == "__main__":
    main()
