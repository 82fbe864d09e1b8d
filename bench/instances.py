"""Instances benchmark: a field of bunnies and teapots (shared meshes instanced under random
rotations and scales on a grid) against the same scene flattened into one mesh.

    python bench/instances.py [--instances 1000 --width 256 --height 192 --repeats 5 --out out/instances.md]

Meshes: stanford_bunny.ply and utah_teapot.ply from $WARP_ACCEL_SCENES (default ../shared/scenes
beside the repository). One bottom structure per mesh (--kind, default bvh), each normalised to unit
size by its transform; instance k is a bunny with probability --bunny-fraction. Reported:
  * build: bottoms (once per mesh), top level (build_instances), flattening (host, float64) and the
    bvh on the flattened scene;
  * memory: top level + bottoms against the flattened bvh (exact bytes of the structures' arrays);
  * MRay/s, one thread (trace_device, threads=1), median of --repeats after a warm-up, the same rays
    for both: primary (camera over the field, closest hit) and shadow (any hit, from the flattened
    primary hits to a light above the field);
  * agreement: rays whose hit/miss differs between instanced and flattened (expected 0);
  * update_transforms: every instance slightly moved (±0.1, the grid pitch is 1.5) or the instances'
    positions permuted (large motion), top level refit vs rebuilt: time, SAH, MRay/s after.
--no-flat skips the flattened scene (e.g. when it would not fit: 1,000 instances of half bunnies are
~37 M triangles); --max-flat-triangles does so automatically."""

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np
import warp as wp

# the script's own choice (the library changes no Warp setting): no per-module load lines
wp.config.log_level = wp.LOG_WARNING

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(_HERE))
sys.path.insert(0, _HERE)

import warp_accel as wa  # noqa: E402
from warp_accel import rays as R  # noqa: E402
from benchmark import git_commit  # noqa: E402

MESHES = ("stanford_bunny.ply", "utah_teapot.ply")


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def field(meshes, n, bunny_fraction, seed):
    """(mesh index, 4x4 transform) per instance: unit-size objects on a square grid of pitch 1.5,
    random rotation, scale 0.6..1.2 (non-uniform by up to 20% per axis)."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    norm = []
    for s in meshes:
        lo, hi = (b.astype(np.float64) for b in s.bounds)
        norm.append((0.5 * (lo + hi), 1.0 / float(np.max(hi - lo))))
    out = []
    for k in range(n):
        which = 0 if rng.random() < bunny_fraction else 1
        centre, unit = norm[which]
        scale = rng.uniform(0.6, 1.2) * rng.uniform(0.8, 1.2, size=3)
        lin = random_rotation(rng) @ np.diag(scale) * unit
        pos = np.array([(k % side) * 1.5, 0.0, (k // side) * 1.5]) + rng.uniform(-0.2, 0.2, 3) * [1, 0.5, 1]
        t = np.eye(4)
        t[:3, :3] = lin
        t[:3, 3] = pos - lin @ centre
        out.append((which, t))
    return out


def _mesh_centre(meshes, which):
    lo, hi = (b.astype(np.float64) for b in meshes[which].bounds)
    return 0.5 * (lo + hi)


def time_alternating(runs, repeats):
    """Median seconds per named run; the runs alternate (A B A B ...) so that both see the same
    machine load (the CPU machine is shared and noisy)."""
    for fn in runs.values():
        fn()  # warm-up
    ts = {k: [] for k in runs}
    for _ in range(repeats):
        for k, fn in runs.items():
            t0 = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in ts.items()}


def time_runs(fn, repeats):
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


class RaySet:
    def __init__(self, name, o, d, tmax, any_hit, device):
        self.name, self.any_hit, self.n = name, any_hit, len(o)
        self.o = wp.array(o, dtype=wp.vec3, device=device)
        self.d = wp.array(d, dtype=wp.vec3, device=device)
        self.t0 = wp.zeros(len(o), dtype=float, device=device)
        tm = np.full(len(o), np.inf, np.float32) if tmax is None else tmax.astype(np.float32)
        self.t1 = wp.array(tm, dtype=float, device=device)

    def out(self):
        return {k: wp.empty(self.n, dtype=dt, device=self.o.device) for k, dt in
                (("t", float), ("prim", int), ("instance", int), ("u", float), ("v", float), ("cost", int),
                 ("tests", int))}

    def run(self, structure, out):
        structure.trace_device(self.o, self.d, self.t0, self.t1, self.any_hit, out, threads=1)


def fmt_mib(b):
    return f"{b / 2**20:.2f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--instances", type=int, default=1000)
    ap.add_argument("--bunny-fraction", type=float, default=0.5)
    ap.add_argument("--kind", default="bvh", help="bottom-level kind (default bvh)")
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default=None)
    ap.add_argument("--no-flat", action="store_true", help="skip the flattened scene")
    ap.add_argument("--max-flat-triangles", type=int, default=40_000_000)
    ap.add_argument("--flat-max-memory-gib", type=float, default=4.0, help="max_memory_bytes of the flattened bvh")
    ap.add_argument("--out", default="out/instances", help="directory for instances.json and instances.md")
    args = ap.parse_args(argv)
    if args.instances < 1:
        ap.error("--instances must be >= 1")
    dev = wp.get_device(args.device)

    scenes_dir = wa.scenes_dir()
    meshes = []
    for name in MESHES:
        path = os.path.join(scenes_dir, name)
        if not os.path.exists(path):
            sys.exit(f"missing {path} (set WARP_ACCEL_SCENES)")
        meshes.append(wa.load_scene(path))
    log(f"meshes: {', '.join(f'{s.name} ({s.num_triangles:,} tris)' for s in meshes)}")

    t0 = time.perf_counter()
    bottoms = [wa.build(s, args.kind, device=dev) for s in meshes]
    bottom_build = sum(b.stats["build_seconds"] for b in bottoms)
    log(f"bottoms built ({time.perf_counter() - t0:.2f} s incl. compile)")
    items = field(meshes, args.instances, args.bunny_fraction, args.seed)
    counts = np.bincount([w for w, _ in items], minlength=2)
    inst = wa.build_instances([(bottoms[w], t) for w, t in items])
    # the timed build (the first one included module loading and Warp's first-launch costs)
    inst = wa.build_instances([(bottoms[w], t) for w, t in items])
    top_build = inst.stats["build_seconds"]
    tris = inst.stats["triangles"]
    log(f"top level: {args.instances} instances ({counts[0]} bunnies, {counts[1]} teapots), {tris:,} triangles, "
        f"{top_build * 1e3:.2f} ms")

    # rays: a camera over the field, looking down at 35 degrees
    lo = np.min(inst.arrays["leaf_lo"].numpy(), axis=0).astype(np.float64)
    hi = np.max(inst.arrays["leaf_hi"].numpy(), axis=0).astype(np.float64)
    centre, ext = 0.5 * (lo + hi), float(np.max(hi - lo))
    eye = centre + np.array([0.0, 0.45 * ext + 1.0, 0.75 * ext + 1.0])
    from warp_accel.scenes.procedural import box_mesh

    bv, bf = box_mesh(lo, hi)
    box = wa.Scene(bv, bf, name="field box")
    o, d = R.camera_rays(box, args.width, args.height, eye=eye, target=centre, fov=50.0)
    light = centre + np.array([0.3 * ext, ext, 0.2 * ext])
    primary = RaySet("primary", o, d, None, False, dev)

    flat_ok = not args.no_flat and tris <= args.max_flat_triangles
    flat_accel = None
    if flat_ok:
        t0 = time.perf_counter()
        flat = inst.flatten()
        flatten_s = time.perf_counter() - t0
        try:
            flat_accel = wa.build(flat, "bvh", device=dev, max_memory_bytes=int(args.flat_max_memory_gib * 2**30))
        except ValueError as e:  # the bvh's memory budget
            log(f"flattened bvh not built: {e}")
            flat_ok = False
    if flat_accel is not None:
        log(f"flattened: {flat.num_triangles:,} triangles, flatten {flatten_s:.2f} s, "
            f"bvh {flat_accel.stats['build_seconds']:.2f} s")
        ref = flat_accel.trace(o, d)
        so, sd, stmax, _ = R.shadow_rays(flat, ref, o, d, light=light)
        ray_sets = [primary, RaySet("shadow", so, sd, stmax, True, dev)]
    else:
        flat = None
        if not args.no_flat and tris > args.max_flat_triangles:
            log(f"flattened scene skipped ({tris:,} > --max-flat-triangles)")
        hits = inst.trace(o, d)
        m = hits.prim >= 0
        p = o[m] + hits.t[m, None] * d[m]
        sd = (light[None] - p).astype(np.float32)
        so = (p + 1e-4 * sd / np.linalg.norm(sd, axis=1, keepdims=True)).astype(np.float32)
        ray_sets = [primary, RaySet("shadow", so, (light[None] - so).astype(np.float32),
                                    np.full(len(so), 1.0 - 1e-5, np.float32), True, dev)]

    speeds = {}
    agree = {}
    for rs in ray_sets:
        out_i = rs.out()
        runs = {"instanced": lambda: rs.run(inst, out_i)}
        if flat_accel is not None:
            out_f = rs.out()
            runs["flattened"] = lambda: rs.run(flat_accel, out_f)
        for name, t in time_alternating(runs, args.repeats).items():
            speeds[(name, rs.name)] = rs.n / t / 1e6
        if flat_accel is not None:
            agree[rs.name] = int(np.sum((out_i["prim"].numpy() != -1) != (out_f["prim"].numpy() != -1)))
        log(f"{rs.name}: {rs.n:,} rays, instanced {speeds[('instanced', rs.name)]:.3f} MRay/s"
            + (f", flattened {speeds[('flattened', rs.name)]:.3f} MRay/s, hit/miss differ on {agree[rs.name]}"
               if flat_accel is not None else ""))

    # update_transforms: every instance moved a little (refit keeps the topology) or shuffled (large motion)
    rng = np.random.default_rng(args.seed + 1)
    moved = []
    for _, t in items:
        t2 = t.copy()
        t2[:3, 3] += rng.uniform(-0.1, 0.1, 3)
        moved.append(t2)
    updates = []
    shuffled = []
    perm = rng.permutation(len(items))
    centres = [_mesh_centre(meshes, w) for w, _ in items]
    where = [t[:3, :3] @ c + t[:3, 3] for (_, t), c in zip(items, centres)]  # world position of each centre
    for k, (_, t) in enumerate(items):  # large motion: instance k moves to where instance perm[k] was
        t2 = t.copy()
        t2[:3, 3] = where[perm[k]] - t[:3, :3] @ centres[k]
        shuffled.append(t2)
    for label, transforms in (("small motion", moved), ("positions shuffled", shuffled)):
        for mode in ("refit", "rebuild"):
            inst.update_transforms([t for _, t in items], mode="rebuild")
            ts = []
            for _ in range(max(1, args.repeats)):
                inst.update_transforms(transforms, mode=mode)
                ts.append(inst.stats["update_seconds"])
            out_u = primary.out()
            tu = time_runs(lambda: primary.run(inst, out_u), args.repeats)
            updates.append((label, mode, statistics.median(ts), inst.stats["top_sah"], primary.n / tu / 1e6))

    mem_top = inst.stats["memory_bytes"]
    mem_bottoms = inst.stats["bottom_memory_bytes"]
    sh = ray_sets[1].name
    result = {
        "meta": {"command": "python bench/instances.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                 "device": str(dev), "machine": platform.machine(), "warp": wp.__version__,
                 "commit": git_commit(), "date": time.strftime("%Y-%m-%d %H:%M")},
        "instances": args.instances, "counts": [int(c) for c in counts], "meshes": [m.name for m in meshes],
        "kind": args.kind, "triangles": int(tris), "width": args.width, "height": args.height,
        "repeats": args.repeats, "shadow_name": sh,
        "instanced": {"top_build": top_build, "bottom_build": bottom_build, "memory_top": int(mem_top),
                      "memory_bottoms": int(mem_bottoms), "primary": speeds[("instanced", "primary")],
                      "shadow": speeds[("instanced", sh)]},
        "flattened": None if flat_accel is None else {
            "triangles": int(flat.num_triangles), "flatten_seconds": flatten_s,
            "build": flat_accel.stats["build_seconds"], "memory": int(flat_accel.stats["memory_bytes"]),
            "primary": speeds[("flattened", "primary")], "shadow": speeds[("flattened", sh)],
            "differ_primary": agree["primary"], "differ_shadow": agree[sh]},
        "updates": [{"motion": label, "mode": mode, "seconds": s_, "top_sah": sah, "primary": mr}
                    for label, mode, s_, sah, mr in updates],
    }
    text = markdown(result)
    out = args.out
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "instances.json"), "w") as f:
        json.dump(result, f, indent=1)
    with open(os.path.join(out, "instances.md"), "w") as f:
        f.write(text)
    print(text)
    log(f"wrote {out}/instances.json and instances.md")


def markdown(r):
    """The instance tables from the JSON alone."""
    m, ins, fl, sh = r["meta"], r["instanced"], r["flattened"], r["shadow_name"]
    L = ["```", m["command"], "```", "",
         f"Device `{m['device']}` ({m['machine']}), Warp {m['warp']}, commit {m['commit']}, {m['date']}; "
         f"{r['instances']} instances ({r['counts'][0]} x {r['meshes'][0]}, {r['counts'][1]} x {r['meshes'][1]}; "
         f"{r['triangles']:,} triangles instanced) of `{r['kind']}` bottoms; {r['width']}x{r['height']} primary "
         f"rays; one thread, median of {r['repeats']} runs; the same rays for both rows.", "",
         "| scene | build s | memory MiB | primary MRay/s 1T | shadow MRay/s 1T | hit/miss differ p/s |",
         "|---|---|---|---|---|---|",
         f"| instanced (top {ins['top_build'] * 1e3:.2f} ms + bottoms {ins['bottom_build']:.3f} s) "
         f"| {ins['top_build'] + ins['bottom_build']:.3f} | {fmt_mib(ins['memory_top'] + ins['memory_bottoms'])} "
         f"(top {fmt_mib(ins['memory_top'])}) | {ins['primary']:.3f} | {ins['shadow']:.3f} | - |"]
    if fl is not None:
        L += [f"| flattened bvh ({fl['triangles']:,} tris; + {fl['flatten_seconds']:.2f} s flattening) | "
              f"{fl['build']:.3f} | {fmt_mib(fl['memory'])} | {fl['primary']:.3f} | {fl['shadow']:.3f} "
              f"| {fl['differ_primary']}/{fl['differ_shadow']} |", "",
              f"Instanced / flattened: memory {(ins['memory_top'] + ins['memory_bottoms']) / fl['memory']:.4f}x, "
              f"build {(ins['top_build'] + ins['bottom_build']) / fl['build']:.3f}x, primary speed "
              f"{ins['primary'] / fl['primary']:.2f}x, shadow {ins['shadow'] / fl['shadow']:.2f}x."]
    else:
        L += ["", "Flattened scene skipped; shadow rays from the instanced primary hits."]
    L += ["", "| update_transforms | mode | seconds | top SAH | primary MRay/s 1T after |", "|---|---|---|---|---|"]
    for u in r["updates"]:
        L.append(f"| {u['motion']} | {u['mode']} | {u['seconds'] * 1e3:.2f} ms | {u['top_sah']:.2f} | "
                 f"{u['primary']:.3f} |")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
