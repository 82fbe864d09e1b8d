"""Benchmark: every kind on the same rays, speed next to error against wp.Mesh.

    python bench/benchmark.py                      # the embedded default scene (make demo)
    python bench/benchmark.py --scene PATH         # any mesh trimesh reads
    python bench/benchmark.py --shared             # every mesh in $WARP_ACCEL_SCENES (../shared/scenes)

For each structure (and variants: mailboxing on/off, fast/watertight triangle test): build time
(median of --build-repeats), memory, MRay/s of primary, shadow (any-hit) and diffuse rays with one
thread and with all threads (median of --repeats timed traces after a warm-up; kernel compile and
warm-up excluded), the ratio to warp_mesh on the same rays in the same run, and the comparison
counts against warp_mesh adjudicated by the float64 oracle. Writes JSON, Markdown and a PNG per scene
(shaded picture beside the per-pixel cost heatmap, one row per structure)."""

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import numpy as np
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import warp_accel as wa  # noqa: E402
from warp_accel import rays as R  # noqa: E402
from warp_accel.parallel import default_threads  # noqa: E402

INTERIOR_HINTS = ("sponza", "bathroom", "kitchen", "room")
BRUTE_FORCE_MAX_TRIS = 3000
# non-default traversals and builders measured as extra rows
TRAVERSAL_VARIANTS = {"kdtree": ("stack", "restart"), "bvh": ("stackless", "ordered", "heap")}
BUILDER_VARIANTS = {"bvh": ("median", "binned_sah", "sweep_sah")}


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def variants_for(kind, with_variants):
    """(label, params) rows of one kind."""
    rows = [("default", {})]
    if not with_variants or kind == "warp_mesh":
        return rows
    cls = wa.accel._REGISTRY[kind]
    defaults = cls.defaults()
    if "mailbox" in defaults:
        rows.append((f"mailbox={'off' if defaults['mailbox'] else 'on'}", {"mailbox": not defaults["mailbox"]}))
    if defaults.get("expansion_subset_only") is True:
        rows.append(("precise expansion", {"expansion_subset_only": False}))
    if kind in ("uniform_grid", "irregular_grid", "bvh") or kind == "brute_force":
        rows.append(("fast tri test", {"triangle_test": "fast"}))
    builders = BUILDER_VARIANTS.get(kind, (None,))
    for builder in builders:
        for traversal in TRAVERSAL_VARIANTS.get(kind, (None,)):
            params = {}
            if builder is not None and builder != defaults.get("builder"):
                params["builder"] = builder
            if traversal is not None and traversal != defaults.get("traversal"):
                params["traversal"] = traversal
            if params:
                rows.append((" ".join(f"{k}={v}" for k, v in params.items()), params))
    return rows


class RaySet:
    def __init__(self, name, o, d, tmax, any_hit, device):
        self.name, self.any_hit, self.n = name, any_hit, len(o)
        self.o_np, self.d_np = o, d
        self.tmax_np = np.full(len(o), np.inf, np.float32) if tmax is None else tmax.astype(np.float32)
        self.o = wp.array(o, dtype=wp.vec3, device=device)
        self.d = wp.array(d, dtype=wp.vec3, device=device)
        self.t0 = wp.zeros(len(o), dtype=float, device=device)
        self.t1 = wp.array(self.tmax_np, dtype=float, device=device)
        self.out = {k: wp.empty(len(o), dtype=dt, device=device)
                    for k, dt in (("t", float), ("prim", int), ("u", float), ("v", float), ("cost", int))}

    def trace(self, accel, threads):
        accel.trace_device(self.o, self.d, self.t0, self.t1, self.any_hit, self.out, threads)

    def hits(self):
        return wa.Hits(**{k: a.numpy().copy() for k, a in self.out.items()})


def time_trace(accel, rs, threads, repeats, stat=statistics.median):
    rs.trace(accel, threads)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rs.trace(accel, threads)
        times.append(time.perf_counter() - t0)
    return stat(times)


def make_rays(scene, width, height, device, inside):
    o, d = R.camera_rays(scene, width, height, inside=inside, device=device)
    ref = wa.build(scene, "warp_mesh", device=device)
    prim = ref.trace(o, d)
    so, sd, stmax, _ = R.shadow_rays(scene, prim, o, d, light=R.default_light(scene, inside=inside), device=device)
    do, dd, _ = R.diffuse_rays(scene, prim, o, d, seed=1, device=device)
    return [
        RaySet("primary", o, d, None, False, device),
        RaySet("shadow", so, sd, stmax, True, device),
        RaySet("diffuse", do, dd, None, False, device),
    ]


def shade(scene, hits, d, width, height):
    """Diagnostic shading: |cos| between the geometric normal and the view ray."""
    img = np.zeros(len(hits.prim), np.float32)
    h = hits.prim >= 0
    tv = scene.tri_vertices[hits.prim[h]].astype(np.float64)
    n = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    dn = d[h] / np.linalg.norm(d[h], axis=1, keepdims=True)
    img[h] = 0.15 + 0.85 * np.abs(np.einsum("ij,ij->i", n, dn))
    return (np.clip(img, 0, 1) * 255).astype(np.uint8).reshape(height, width)


def heat(cost, vmax, width, height):
    """Cost (cells/nodes + triangles) -> black-blue-red-yellow-white."""
    x = np.clip(cost.astype(np.float64) / max(vmax, 1), 0, 1)
    stops = np.array([[0, 0, 0], [30, 30, 200], [220, 40, 40], [250, 220, 40], [255, 255, 255]], np.float64)
    pos = x * (len(stops) - 1)
    i = np.minimum(pos.astype(int), len(stops) - 2)
    f = (pos - i)[:, None]
    rgb = stops[i] * (1 - f) + stops[i + 1] * f
    return rgb.astype(np.uint8).reshape(height, width, 3)


def write_png(path, panels, width, height, vmax):
    from PIL import Image, ImageDraw

    label_h = 14
    img = Image.new("RGB", (2 * width, len(panels) * (height + label_h)), (40, 40, 40))
    draw = ImageDraw.Draw(img)
    for r, (label, shaded, heatmap, mean_cost) in enumerate(panels):
        y = r * (height + label_h)
        draw.text((3, y + 1), f"{label}", fill=(255, 255, 255))
        draw.text((width + 3, y + 1), f"cost/ray mean {mean_cost:.1f} (scale 0..{vmax:.0f})", fill=(255, 255, 255))
        img.paste(Image.fromarray(shaded).convert("RGB"), (0, y + label_h))
        img.paste(Image.fromarray(heatmap), (width, y + label_h))
    img.save(path)


def thread_modes(device):
    """(all threads, thread counts to time): [1, all] on the CPU, [1] on a GPU."""
    all_threads = default_threads() if wp.get_device(device).is_cpu else 1
    return all_threads, ([1] if all_threads == 1 else [1, all_threads])


def bench_variant(scene, kind, label, params, ray_sets, modes, refs, oracle, args, device):
    """Builds one (kind, params) and times/compares it on ray_sets. ``refs`` (ray-set name ->
    (hits, speed entry)) is filled by the first warp_mesh default row, which must come first.
    Returns (row, panel); panel is None without a primary ray set or when the build failed."""
    try:
        builds = []
        accel = None
        for _ in range(args.build_repeats):
            accel = wa.build(scene, kind, device=device, **params)
            builds.append(accel.stats["build_seconds"])
    except Exception as e:  # a kind that cannot build this scene is reported, not hidden
        log(f"    build failed: {e!r}")
        return {"kind": kind, "variant": label, "error": repr(e)}, None
    row = {"kind": kind, "variant": label, "params": params, "build_seconds": statistics.median(builds),
           "memory_bytes": accel.stats["memory_bytes"],
           "stats": {k: v for k, v in accel.stats.items() if isinstance(v, (int, float, str, dict, list))},
           "rays": {}}
    panel = None
    is_ref = kind == "warp_mesh" and label == "default" and not params
    for rs in ray_sets:
        entry = {"n": rs.n}
        for th in modes:
            sec = time_trace(accel, rs, th, args.repeats, getattr(args, "trace_stat", statistics.median))
            entry[f"mrays_{th}t"] = rs.n / sec / 1e6
        hits = rs.hits()
        entry["mean_cost"] = float(hits.cost.mean())
        entry["hit_rays"] = int((hits.prim != -1).sum())
        if is_ref and rs.name not in refs:
            refs[rs.name] = (hits, entry)
        else:
            cmp = wa.compare(hits, refs[rs.name][0], scene, rs.o_np, rs.d_np, 0.0, rs.tmax_np,
                             any_hit=rs.any_hit, oracle=oracle)
            entry["compare"] = cmp.as_dict()
            entry["compare"]["ours_wrong_rays"] = cmp.ours_wrong_rays[:20]
            entry["compare"]["ref_wrong_rays"] = cmp.ref_wrong_rays[:20]
        for th in modes:
            entry[f"ratio_{th}t"] = entry[f"mrays_{th}t"] / refs[rs.name][1][f"mrays_{th}t"]
        if rs.name == "primary":
            panel = (f"{kind} [{label}]", shade(scene, hits, rs.d_np, args.width, args.height),
                     hits.cost, float(hits.cost.mean()))
        row["rays"][rs.name] = entry
    return row, panel


def bench_scene(scene, args, device, inside):
    log(f"== {scene.name}: {scene.num_triangles} triangles, device {device}")
    ray_sets = make_rays(scene, args.width, args.height, device, inside)
    kinds = args.kinds or [k for k in wa.kinds() if k != "brute_force" or scene.num_triangles <= BRUTE_FORCE_MAX_TRIS]
    if "warp_mesh" not in kinds:
        kinds = ["warp_mesh"] + kinds
    all_threads, modes = thread_modes(device)
    rows = []
    refs = {}
    panels = []
    oracle = wa.Oracle(scene)
    for kind in kinds:
        for label, params in variants_for(kind, args.variants):
            log(f"  {kind} [{label}] ...")
            row, panel = bench_variant(scene, kind, label, params, ray_sets, modes, refs, oracle, args, device)
            rows.append(row)
            if "error" in row:
                continue
            if panel is not None:
                panels.append(panel)
            p = row["rays"]["primary"]
            log(f"    build {row['build_seconds']:.3f}s  mem {row['memory_bytes'] / 2**20:.2f} MiB  "
                f"primary {p['mrays_1t']:.2f} MRay/s (x{p['ratio_1t']:.2f})")
    png = None
    if panels and args.out:
        vmax = float(np.percentile(np.concatenate([c for _, _, c, _ in panels]), 99))
        png = os.path.join(args.out, f"{safe(scene.name)}.png")
        write_png(png, [(l, s, heat(c, vmax, args.width, args.height), m) for l, s, c, m in panels],
                  args.width, args.height, vmax)
    result = {"scene": scene.name, "triangles": scene.num_triangles, "inside_view": inside,
              "resolution": [args.width, args.height], "threads_all": all_threads, "rows": rows, "png": png}
    if getattr(args, "keep_panels", False):  # numpy images for the report's composite (not JSON)
        result["panels"] = panels
    return result


def safe(name):
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in os.path.splitext(name)[0])


def git_commit():
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip() or None
    except OSError:
        return None


def markdown(result):
    lines = []
    meta = result["meta"]
    lines.append(f"Device `{meta['device']}` ({meta['cpu']}), Warp {meta['warp']}, commit {meta['commit']}, "
                 f"{meta['resolution'][0]}x{meta['resolution'][1]} primary rays, median of {meta['repeats']} runs; "
                 f"ratios are to `warp_mesh` on the same rays in the same run. Errors: oracle-confirmed wrong "
                 f"results of the row / of `warp_mesh` among the rays where they disagree.")
    for sc in result["scenes"]:
        th = sc["threads_all"]
        lines.append("")
        lines.append(f"**{sc['scene']}** ({sc['triangles']:,} triangles)")
        lines.append("")
        hdr = ("| kind | variant | build s | memory MiB | primary MRay/s 1T (ratio) | shadow 1T (ratio) | "
               f"diffuse 1T (ratio) | primary {th}T (ratio) | {th}T/1T | disagree p/s/d | errors ours/ref |")
        lines.append(hdr)
        lines.append("|" + "---|" * hdr.count("|")[:-1] if False else "|" + "|".join(["---"] * (hdr.count("|") - 1)) + "|")
        for r in sc["rows"]:
            if "error" in r:
                lines.append(f"| {r['kind']} | {r['variant']} | build failed: {r['error'][:60]} |")
                continue
            ry = r["rays"]
            cell = lambda n, t: f"{ry[n][f'mrays_{t}t']:.2f} ({ry[n][f'ratio_{t}t']:.2f}x)"
            dis = "/".join(str(ry[n].get("compare", {}).get("hit_miss", 0) + ry[n].get("compare", {}).get("t_diff", 0))
                           for n in ("primary", "shadow", "diffuse"))
            ow = sum(ry[n].get("compare", {}).get("ours_wrong", 0) for n in ry)
            rw = sum(ry[n].get("compare", {}).get("ref_wrong", 0) for n in ry)
            scale = f"{ry['primary'][f'mrays_{th}t'] / ry['primary']['mrays_1t']:.2f}" if th > 1 else "-"
            lines.append(f"| {r['kind']} | {r['variant']} | {r['build_seconds']:.3f} | {r['memory_bytes'] / 2**20:.2f} | "
                         f"{cell('primary', 1)} | {cell('shadow', 1)} | {cell('diffuse', 1)} | "
                         f"{cell('primary', th) if th > 1 else '-'} | {scale} | {dis} | {ow}/{rw} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", action="append", help="mesh file (repeatable)")
    ap.add_argument("--shared", action="store_true", help="every .ply in the shared scenes directory")
    ap.add_argument("--kinds", nargs="*", help="kinds to run (default: all; brute_force only on small scenes)")
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--build-repeats", type=int, default=3)
    ap.add_argument("--no-variants", dest="variants", action="store_false")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--report", action="store_true", help="alias of --shared with the default scene too")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    from scenes.procedural import default_scene

    jobs = []
    if args.scene:
        jobs += [(wa.load_scene(p), None) for p in args.scene]
    if args.shared or args.report:
        d = wa.scenes_dir()
        if not os.path.isdir(d):
            raise SystemExit(f"no scenes directory at {d} (set WARP_ACCEL_SCENES)")
        jobs += [(wa.load_scene(os.path.join(d, f)), None) for f in sorted(os.listdir(d)) if f.endswith(".ply")]
    if not jobs or args.report:
        jobs.insert(0, (default_scene(), True))
    dev = wp.get_device(args.device)
    result = {"meta": {"device": str(dev), "cpu": dev.name if not dev.is_cpu else platform.processor() or platform.machine(),
                       "warp": wp.config.version, "commit": git_commit(), "python": platform.python_version(),
                       "resolution": [args.width, args.height], "repeats": args.repeats,
                       "threads_all": default_threads(), "date": time.strftime("%Y-%m-%d %H:%M")},
              "scenes": []}
    for scene, inside in jobs:
        if inside is None:
            inside = any(h in scene.name.lower() for h in INTERIOR_HINTS)
        result["scenes"].append(bench_scene(scene, args, args.device, inside))
        with open(os.path.join(args.out, "results.json"), "w") as f:
            json.dump(result, f, indent=1, default=float)
    md = markdown(result)
    with open(os.path.join(args.out, "results.md"), "w") as f:
        f.write(md)
    print(md)
    log(f"wrote {args.out}/results.json, results.md and one PNG per scene")


if __name__ == "__main__":
    main()
