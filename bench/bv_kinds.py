"""Benchmark of the BVH's node volumes (issue 14 item 5): spheres and 14-DOPs against boxes on the same
tree, binary ordered-stack traversal, one host thread.

    python bench/bv_kinds.py                          # contemporary_bathroom, stanford_bunny, igea
    python bench/bv_kinds.py --scenes stanford_bunny --views 1 --width 64 --height 48 --out out/bv.json

Per scene: the bvh with traversal="ordered" (boxes) and with each other bounding_volume: the same
binned-SAH tree (checked node for node), so only the volume each node test uses differs; their build
seconds (all passes), the volume pass's seconds, the tree's bytes (binary nodes + volumes) and the
structure's total. Per seeded view (bench/benchmark.py's interior / orbit views, as bench/packets.py):
the camera grid and the shadow rays of its hits to the default light (compacted, any hit). Every
volume traces the same rays with ``trace_device`` on one thread, timed interleaved (each warmed up
once, then round-robin) so that the machine's load hits them alike, median of --repeats. Reported:
MRay/s, the ratio to the boxes, volume tests per ray (the traversal's node visits: one test each),
triangle tests per ray, and mismatches against the boxes (primary: t bit for bit and hit/miss;
shadow: hit/miss), which must be 0."""

import os
import sys

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import benchmark as B  # noqa: E402  (views, scene resolution, git state)
import packets as PK  # noqa: E402  (device arrays and the interleaved timer of the packet benchmark)
import warp_accel as wa  # noqa: E402
from warp_accel import rays as R  # noqa: E402
from warp_accel.bvh import BOUNDING_VOLUMES  # noqa: E402

DEFAULT_SCENES = ["contemporary_bathroom", "stanford_bunny", "igea"]
VOLUMES = tuple(BOUNDING_VOLUMES)  # "aabb" first: the reference


def build_volume(sc, bv, dev):
    params = {"traversal": "ordered", "bounding_volume": bv}
    wa.build(sc, "bvh", device=dev, **params)  # compile / warm-up
    acc = wa.build(sc, "bvh", device=dev, **params)
    tree = acc.arrays["nodes"].capacity + (acc.arrays["bounding_volumes"].capacity
                                          if "bounding_volumes" in acc.arrays else 0)
    return acc, {"build_seconds": acc.stats["build_seconds"],
                 "volume_pass_seconds": acc.stats["pass_seconds"].get("volumes", 0.0),
                 "tree_bytes": int(tree), "memory_bytes": acc.stats["memory_bytes"],
                 "bytes_per_node": acc.stats["node_bytes"] + acc.stats["bounding_volume_bytes"],
                 "nodes": acc.stats["nodes"]}


def bench_view(sc, accels, light, eye, target, args, dev):
    H, W = args.height, args.width
    o, d = R.camera_rays(sc, W, H, eye=eye, target=target, up=B.UP, fov=B.FOV, device=dev)
    prim = accels["aabb"].trace(o, d, threads=1)
    so, sd, st, _ = R.shadow_rays(sc, prim, o, d, light=light, compact=True, device=dev)
    res = {}
    for name, (ro, rd, rt, any_hit) in {"primary": (o, d, None, False), "shadow": (so, sd, st, True)}.items():
        n = len(ro)
        if n == 0:
            continue
        go, gd = PK.dev_vec3(ro, dev), PK.dev_vec3(rd, dev)
        gt = PK.dev_f(rt, dev) if rt is not None else float("inf")
        outs = {bv: PK.out_arrays(n, dev) for bv in VOLUMES}
        methods = {bv: (lambda bv=bv: accels[bv].trace_device(go, gd, 0.0, gt, any_hit, outs[bv], threads=1))
                   for bv in VOLUMES}
        secs = PK.run_interleaved(methods, args.repeats)
        got = {bv: {k: a.numpy() for k, a in outs[bv].items()} for bv in VOLUMES}
        ref = got["aabb"]
        entry = {"rays": n}
        for bv in VOLUMES:
            a = got[bv]
            wrong_hit = int(((a["prim"] >= 0) != (ref["prim"] >= 0)).sum())
            wrong_t = 0 if any_hit else int((a["t"].view(np.uint32) != ref["t"].view(np.uint32)).sum())
            entry[bv] = {"seconds": secs[bv], "mrays": n / secs[bv] / 1e6,
                         "speed_vs_aabb": secs["aabb"] / secs[bv],
                         "bv_tests_per_ray": float((a["cost"] - a["tests"]).mean()),
                         "tri_tests_per_ray": float(a["tests"].mean()),
                         "hit_mismatches": wrong_hit, "t_mismatches": wrong_t}
        res[name] = entry
    return res


def bench_scene(spec, args, dev):
    sc = B.resolve_scene(spec)
    stem = os.path.splitext(os.path.basename(sc.name))[0]
    inside = stem in PK.INTERIORS
    accels, builds = {}, {}
    for bv in VOLUMES:
        accels[bv], builds[bv] = build_volume(sc, bv, dev)
    ref_nodes = accels["aabb"].arrays["nodes"].numpy()
    same_tree = {bv: bool(np.array_equal(accels[bv].arrays["nodes"].numpy(), ref_nodes)) for bv in VOLUMES}
    light = R.default_light(sc, inside=inside)
    out = {"scene": stem, "triangles": sc.num_triangles, "inside": inside, "builds": builds, "same_tree": same_tree,
           "views": []}
    for i in range(args.views):
        rng = np.random.default_rng(B.view_seed(args.seed, i))
        if inside:
            eye, target, _ = B.interior_view(sc, rng, accels["aabb"])
        else:
            eye, target, _ = B.orbit_view(sc, rng, args.width / args.height)
        v = bench_view(sc, accels, light, eye, target, args, dev)
        v["eye"], v["target"] = [float(x) for x in eye], [float(x) for x in target]
        out["views"].append(v)
        B.log(f"{stem} view {i}: " + ", ".join(f"{s} {bv} x{v[s][bv]['speed_vs_aabb']:.2f}" for s in ("primary", "shadow")
                                                if s in v for bv in VOLUMES if bv != "aabb"))
    return out


def markdown(result):
    lines = ["| scene | rays | volume | MRay/s | × aabb | volume tests / ray | triangle tests / ray | mismatches |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for sc, s, views, n in B.views_by_ray_set(result):
        w = np.array([v["rays"] for v in views], np.float64)
        for bv in VOLUMES:
            secs = sum(v[bv]["seconds"] for v in views)
            ratio = "1" if bv == "aabb" else f"{PK.geomean([v[bv]['speed_vs_aabb'] for v in views]):.2f}"
            bvt = np.average([v[bv]["bv_tests_per_ray"] for v in views], weights=w)
            tri = np.average([v[bv]["tri_tests_per_ray"] for v in views], weights=w)
            mm = sum(v[bv]["hit_mismatches"] + v[bv]["t_mismatches"] for v in views)
            lines.append(f"| {sc['scene']} | {s} {n:,} | {bv} | {n / secs / 1e6:.3f} | {ratio} | {bvt:.2f} | "
                         f"{tri:.2f} | {mm} |")
    lines += ["", "| scene | triangles | volume | same tree | bytes / node | tree MiB | total MiB | build s | "
              "volume pass s |", "|---|---:|---|---|---:|---:|---:|---:|---:|"]
    for sc in result["scenes"]:
        for bv in VOLUMES:
            b = sc["builds"][bv]
            lines.append(f"| {sc['scene']} | {sc['triangles']:,} | {bv} | {'yes' if sc['same_tree'][bv] else 'NO'} | "
                         f"{b['bytes_per_node']} | {b['tree_bytes'] / 2**20:.2f} | {b['memory_bytes'] / 2**20:.2f} | "
                         f"{b['build_seconds']:.3f} | {b['volume_pass_seconds']:.3f} |")
    traced = (f"binary ordered-stack traversal on one tree per scene (the boxes' binned SAH), "
              f"{result['width']}x{result['height']} pixels")
    return B.view_bench_markdown(result, traced, lines, timing_note=", ratios are from one interleaved run")


def main(argv=None):
    args = B.view_bench_parser(__doc__, DEFAULT_SCENES).parse_args(argv)
    B.run_view_bench("bv_kinds.py", argv, args, bench_scene, markdown)


if __name__ == "__main__":
    main()
