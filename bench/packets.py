"""Benchmark of ray packets and the light buffer against per-ray BVH traversal, one host thread.

    python bench/packets.py                                     # the four interiors + stanford_bunny
    python bench/packets.py --scenes dabrovic_sponza --views 1 --width 128 --height 96 --out out/packets.json

Per scene, the default BVH build; per seeded view (bench/benchmark.py's interior / orbit views, same
seeds): the camera grid (H, W) and the shadow rays of its hits to the default light (interiors: the
light inside the room, rays from the primary hit points).
- Packets: ``accel.trace_device`` (the per-ray 4-wide traversal) against
  ``packets.trace_packets_device`` with 2x2 and 4x4 packets on the same rays. Primary: the whole grid;
  shadow: per-ray traces the compacted shadow rays (only the hit pixels), packets the grid with empty
  intervals at the misses (retired at once); MRay/s counts the real rays for both.
- Light buffer (interiors): ``LightBuffer(accel, light)`` any-hit against the BVH's any-hit on the
  compacted shadow rays; its build time and memory; the share of rays its lists answered.
Correctness on every ray: packets' closest t bit for bit and hit decisions against the per-ray BVH;
light buffer and packet shadow decisions against the BVH's; on --bf-subset rays per view also
against brute force (same triangle test). Timing: device arrays, after a warm-up; the median of
--repeats, the methods interleaved in each repeat so that the machine's load hits them alike.
Visits: per-ray = wide nodes visited per ray; packets: fetches = wide nodes the packet visited / its
rays, boxes = ray_box4 tests per ray (one per node a ray is asked about)."""

import os
import statistics
import sys
import time

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import benchmark as B  # noqa: E402  (the views and scene resolution of the main benchmark)
import warp_accel as wa  # noqa: E402
from warp_accel import packets as P  # noqa: E402
from warp_accel import rays as R  # noqa: E402
from warp_accel.light_buffer import LightBuffer  # noqa: E402

INTERIORS = ("dabrovic_sponza", "sibenik", "contemporary_bathroom", "country_kitchen", "cornell_box_original")
DEFAULT_SCENES = ["dabrovic_sponza", "sibenik", "contemporary_bathroom", "country_kitchen", "stanford_bunny"]
PACKETS = ((2, 2), (4, 4))


def out_arrays(n, dev, fetches=False):
    keys = ("t", "prim", "u", "v", "cost", "tests") + (("fetches",) if fetches else ())
    return {k: wp.empty(n, dtype=float if k in ("t", "u", "v") else int, device=dev) for k in keys}


def dev_vec3(a, dev):
    return wp.array(np.ascontiguousarray(a, np.float32).reshape(-1, 3), dtype=wp.vec3, device=dev)


def dev_f(a, dev):
    return wp.array(np.ascontiguousarray(a, np.float32).reshape(-1), dtype=float, device=dev)


def timed(fn, repeats):
    """fn() once to warm up, then per repeat; returns a list of callables' times (seconds)."""
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return ts


def run_interleaved(methods, repeats):
    """methods: name -> fn; each warmed up once, then timed round-robin; name -> median seconds."""
    for fn in methods.values():
        fn()
    ts = {k: [] for k in methods}
    for _ in range(repeats):
        for k, fn in methods.items():
            t = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in ts.items()}


def bench_view(sc, accel, lb, light, eye, target, args, dev, bf):
    H, W = args.height, args.width
    o, d = R.camera_rays(sc, W, H, eye=eye, target=target, up=B.UP, fov=B.FOV, device=dev)
    prim = accel.trace(o, d, threads=1)
    so, sd, st, mask = R.shadow_rays(sc, prim, o, d, light=light, compact=False, device=dev)
    res = {"primary_rays": H * W, "shadow_rays": int(mask.sum())}
    sets = {"primary": (o, d, None, False), "shadow": (so, sd, st, True)}
    for name, (ro, rd, rt, any_hit) in sets.items():
        go, gd = dev_vec3(ro, dev), dev_vec3(rd, dev)
        gt = dev_f(rt, dev) if rt is not None else float("inf")
        if any_hit:  # per-ray: only the real shadow rays
            po, pd, pt = dev_vec3(ro[mask], dev), dev_vec3(rd[mask], dev), dev_f(rt[mask], dev)
            n_ref = int(mask.sum())
        else:
            po, pd, pt, n_ref = go, gd, gt, H * W
        n_real = n_ref
        if n_real == 0:
            continue
        ref_out = out_arrays(n_ref, dev)
        methods = {"per-ray": lambda: accel.trace_device(po, pd, 0.0, pt, any_hit, ref_out, threads=1)}
        pk_out = {}
        for pk in PACKETS:
            pk_out[pk] = out_arrays(H * W, dev, fetches=True)
            methods[f"packet {pk[0]}x{pk[1]}"] = (lambda pk=pk: P.trace_packets_device(
                accel, go, gd, 0.0, gt, (H, W), pk, any_hit, pk_out[pk], threads=1))
        lb_out = None
        if any_hit and lb is not None:
            lb_out = out_arrays(n_ref, dev)
            methods["light buffer"] = lambda: lb.trace_device(po, pd, 0.0, pt, True, lb_out, threads=1)
        secs = run_interleaved(methods, args.repeats)
        ref = {k: a.numpy() for k, a in ref_out.items()}
        sel = mask if any_hit else np.ones(H * W, bool)
        entry = {"rays": n_real, "per-ray": {"seconds": secs["per-ray"], "mrays": n_real / secs["per-ray"] / 1e6,
                                            "visits_per_ray": float((ref["cost"] - ref["tests"]).mean()),
                                            "tests_per_ray": float(ref["tests"].mean())}}
        for pk in PACKETS:
            a = {k: v.numpy()[sel] for k, v in pk_out[pk].items()}
            key = f"packet {pk[0]}x{pk[1]}"
            wrong_hit = int(((a["prim"] >= 0) != (ref["prim"] >= 0)).sum())
            wrong_t = 0 if any_hit else int((a["t"].view(np.uint32) != ref["t"].view(np.uint32)).sum())
            entry[key] = {"seconds": secs[key], "mrays": n_real / secs[key] / 1e6,
                          "speedup_vs_per_ray": secs["per-ray"] / secs[key],
                          "fetches_per_ray": float(a["fetches"].mean()) / (pk[0] * pk[1]),
                          "boxes_per_ray": float((a["cost"] - a["tests"]).mean()),
                          "tests_per_ray": float(a["tests"].mean()),
                          "hit_decision_mismatches": wrong_hit, "t_mismatches": wrong_t,
                          "prim_differs": int((a["prim"] != ref["prim"]).sum())}
        if lb_out is not None:
            a = {k: v.numpy() for k, v in lb_out.items()}
            keys = lb.segment_cells(ro[mask], rd[mask], 0.0, rt[mask])
            entry["light buffer"] = {"seconds": secs["light buffer"], "mrays": n_real / secs["light buffer"] / 1e6,
                                     "visits_per_ray": float((a["cost"] - a["tests"]).mean()),
                                     "speedup_vs_per_ray": secs["per-ray"] / secs["light buffer"],
                                     "answered_by_cell": float(np.mean(keys >= 0)),
                                     "finished_in_lists": float(np.mean((a["cost"] - a["tests"]) == 1)),
                                     "tests_per_ray": float(a["tests"].mean()),
                                     "hit_decision_mismatches": int(((a["prim"] >= 0) != (ref["prim"] >= 0)).sum())}
        # brute force on a subset
        if args.bf_subset and bf is not None:
            idx = np.random.default_rng(0).choice(n_ref, size=min(args.bf_subset, n_ref), replace=False)
            fo, fd = (ro[mask], rd[mask]) if any_hit else (ro, rd)
            ft = rt[mask][idx] if any_hit else np.inf
            hb = bf.trace(fo[idx], fd[idx], tmax=ft, any_hit=any_hit)
            hit_b = hb.prim >= 0
            sub = {"rays": len(idx), "per-ray": int(((ref["prim"][idx] >= 0) != hit_b).sum())}
            for pk in PACKETS:
                a = pk_out[pk]["prim"].numpy()[sel][idx]
                sub[f"packet {pk[0]}x{pk[1]}"] = int(((a >= 0) != hit_b).sum())
            if lb_out is not None:
                sub["light buffer"] = int(((lb_out["prim"].numpy()[idx] >= 0) != hit_b).sum())
            entry["brute_force_hit_mismatches"] = sub
        res[name] = entry
    return res


def bench_scene(spec, args, dev):
    sc = B.resolve_scene(spec)
    inside = sc.name in INTERIORS or os.path.splitext(os.path.basename(spec))[0] in INTERIORS
    t = time.perf_counter()
    accel = wa.build(sc, "bvh", device=dev)
    bvh_build = time.perf_counter() - t
    light = R.default_light(sc, inside=inside)
    lb = None
    out = {"scene": os.path.splitext(sc.name)[0], "triangles": sc.num_triangles, "inside": inside, "bvh_build_seconds": bvh_build,
           "bvh_memory_bytes": accel.stats["memory_bytes"], "light": [float(x) for x in light]}
    if inside:
        LightBuffer(accel, light)  # compile / warm-up
        t = time.perf_counter()
        lb = LightBuffer(accel, light)
        out["light_buffer"] = {"build_seconds": time.perf_counter() - t,
                               **{k: lb.stats[k] for k in ("resolution", "references", "references_per_triangle",
                                                           "near_list", "mean_list", "max_list_length", "max_list",
                                                           "memory_bytes", "pass_seconds")}}
    bf = wa.build(sc, "brute_force", device=dev) if args.bf_subset else None
    out["views"] = []
    for i in range(args.views):
        rng = np.random.default_rng(B.view_seed(args.seed, i))
        if inside:
            eye, target, _ = B.interior_view(sc, rng, accel)
        else:
            eye, target, _ = B.orbit_view(sc, rng, args.width / args.height)
        v = bench_view(sc, accel, lb, light, eye, target, args, dev, bf)
        v["eye"], v["target"] = [float(x) for x in eye], [float(x) for x in target]
        out["views"].append(v)
        B.log(f"{sc.name} view {i}: " + ", ".join(
            f"{s} {m} x{v[s][m]['speedup_vs_per_ray']:.2f}" for s in ("primary", "shadow") if s in v
            for m in v[s] if isinstance(v[s][m], dict) and "speedup_vs_per_ray" in v[s][m]))
    return out


def geomean(xs):
    xs = [x for x in xs if x > 0]
    return float(np.exp(np.mean(np.log(xs)))) if xs else float("nan")


def markdown(result):
    lines = ["| scene | rays | method | MRay/s | × per-ray | visits or fetches / ray | boxes / ray | tests / ray | "
             "mismatches |", "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for sc, s, views, n in B.views_by_ray_set(result):
        for m in ["per-ray"] + [f"packet {a}x{b}" for a, b in PACKETS] + ["light buffer"]:
            if m not in views[0]:
                continue
            secs = sum(v[m]["seconds"] for v in views)
            ratio = "1" if m == "per-ray" else f"{geomean([v[m]['speedup_vs_per_ray'] for v in views]):.2f}"
            vis = np.mean([v[m].get("visits_per_ray", v[m].get("fetches_per_ray", np.nan)) for v in views])
            box = np.mean([v[m].get("boxes_per_ray", np.nan) for v in views])
            tests = np.mean([v[m]["tests_per_ray"] for v in views])
            mm = sum(v[m].get("hit_decision_mismatches", 0) + v[m].get("t_mismatches", 0) for v in views)
            extra = ""
            if m == "light buffer":
                extra = f" (cells answer {100 * np.mean([v[m]['finished_in_lists'] for v in views]):.0f} %)"
            lines.append(f"| {sc['scene']} | {s} {n:,} | {m}{extra} | {n / secs / 1e6:.3f} | {ratio} | "
                         f"{vis:.2f} | {'' if np.isnan(box) else f'{box:.2f}'} | {tests:.2f} | {mm} |")
    lines += ["", "| scene | light buffer R | refs / triangle | near list | mean list | MiB (BVH MiB) | build s (BVH s) |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for sc in result["scenes"]:
        lbs = sc.get("light_buffer")
        if lbs:
            lines.append(f"| {sc['scene']} | {lbs['resolution']} | {lbs['references_per_triangle']:.1f} | "
                         f"{lbs['near_list']} | {lbs['mean_list']:.1f} | {lbs['memory_bytes'] / 2**20:.1f} "
                         f"({sc['bvh_memory_bytes'] / 2**20:.1f}) | {lbs['build_seconds']:.2f} "
                         f"({sc['bvh_build_seconds']:.2f}) |")
    return B.view_bench_markdown(result, f"{result['width']}x{result['height']} pixels", lines,
                                 timing_note=", ratios are from one run")


def main(argv=None):
    ap = B.view_bench_parser(__doc__, DEFAULT_SCENES)
    ap.add_argument("--bf-subset", type=int, default=200, help="rays per view and set checked against brute force")
    B.run_view_bench("packets.py", argv, ap.parse_args(argv), bench_scene, markdown, kernels=P._kernels())


if __name__ == "__main__":
    main()
