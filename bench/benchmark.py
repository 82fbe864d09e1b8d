"""Benchmark: every kind on the same rays from K seeded views per scene, speed next to error against wp.Mesh.

    python bench/benchmark.py                         # the embedded default scene (make demo)
    python bench/benchmark.py --scene PATH            # any mesh trimesh reads (repeatable)
    python bench/benchmark.py --scene stanford_bunny  # a shared scene by name, or a procedural scene (room, sphere, ...)
    python bench/benchmark.py --shared                # every mesh in $WARP_ACCEL_SCENES (../shared/scenes)
    python bench/benchmark.py --quick --shared        # CI-sized: 2 views, 64x48 rays, 2 repeats, default variants
    python bench/benchmark.py --kinds bvh kdtree      # only these kinds (warp_mesh is always measured)

Other options: --views K, --seed S, --width/--height, --repeats, --build-repeats, --no-variants /
--variants, --speed-ref warp|exact, --no-embree, --png, --device, --out (default out/bench).

The multi-view protocol (issue 10, "a benchmark protocol that cannot be tuned to one view"):

- Each scene is an *interior* or an *object*: the shared scenes README says which for the shared scenes;
  any other scene is classed by one geometric rule: random rays from random points of the central
  80 % of its box; interior when at least half of them hit and at least 70 % of the hits see front
  faces (inside a room one sees the faces modelled to be seen, inside a closed object its back faces;
  on the shared scenes the rule agrees with the README: interiors 0.87-0.98, objects 0.11-0.47). No
  per-scene setting exists anywhere.
- K seeded views per scene (--views, default 8; --quick 2). Interiors: eye at a random point of the
  central 80 % of the box, accepted when it sees the room (probe rays: at least half hit, at least half
  of the hits on front faces, median hit distance >= 5 % of the diagonal), random azimuth, elevation
  within +-30 deg.
  Objects: orbit views at a random azimuth and elevation (sin(elevation) uniform in [-0.5, 0.9]) around
  the box centre, looking at it, at 1.1x the distance where the sphere around the box's largest extent
  fits the field of view (the object fills the picture).
  y is up, 60 deg vertical field of view. Same --seed, same rays.
- Per view: primary rays (warp_accel.rays.camera_rays), shadow rays to the default light (any-hit)
  and cosine diffuse bounces (closest-hit) from the primary hits of the reference.
- Per row (kind x variant) and ray type: MRay/s with one thread and with all threads, median of
  --repeats timed traces (compile and one warm-up trace per row, ray type and thread count excluded);
  the ratio to wp.Mesh per view (speed reference: warp_mesh interval='warp', Warp's own calls as a user
  writes them; timed first and again last, its per-view time is the median of both), geometric mean
  over views and the worst view; ns per ray; node/cell visits and triangle tests per ray; ns per visit
  (ns per ray / (visits + tests)); build time (median of --build-repeats) and exact memory
  (accel.stats); disagreements with warp_mesh (interval 'exact', the correctness reference) and the
  float64 oracle's verdict on each.
- Embree 4 (embreex, optional extra "peers") as a peer row on the same rays, adjudicated the same way.

Writes results.json (every number), results.md (the command line, summary, targets of issue 10 as
measured, one table per scene), and with --png a PNG per scene (view 0: shaded picture beside the
per-pixel cost heatmap of every default row)."""

import argparse
import json
import math
import os
import platform
import re
import shlex
import statistics
import subprocess
import sys
import time

import numpy as np
import warp as wp

# the script's own choice (the library changes no Warp setting): no per-module load lines
wp.config.log_level = wp.LOG_WARNING

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import warp_accel as wa  # noqa: E402
from warp_accel import rays as R  # noqa: E402
from warp_accel.picture import heat, shade, write_png  # noqa: E402
from machine import cpu_model  # noqa: E402
from warp_accel.classify import (CLASSIFY_MIN_HIT_FRACTION, INTERIOR_FRONT_FRACTION, _unit_dirs,  # noqa: E402,F401
                                 classify, enclosure, shared_scene_classes)
from warp_accel.parallel import default_threads  # noqa: E402

INTERIOR_HINTS = ("sponza", "bathroom", "kitchen", "room")
BRUTE_FORCE_MAX_TRIS = 3000
# non-default traversals and builders measured as extra rows


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def make_hits(**fields):
    """wa.Hits from the fields this version of Hits has (``tests`` is newer than the others)."""
    known = getattr(wa.Hits, "__dataclass_fields__", None)
    return wa.Hits(**({k: v for k, v in fields.items() if k in known} if known else fields))


def variants_for(kind, with_variants, only=None):
    """(label, params) rows of one kind: the variants the kind declares (Accel.variants(), the same
    list the robustness suite runs) plus the fast triangle test; with ``only`` (labels) the default
    and those of them the kind has."""
    if not with_variants or kind == "warp_mesh":
        return [("default", {})]
    rows = list(wa.accel._REGISTRY[kind].variants()) + [("fast tri test", {"triangle_test": "fast"})]
    return [r for r in rows if only is None or r[0] == "default" or r[0] in only]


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
                    for k, dt in (("t", float), ("prim", int), ("u", float), ("v", float), ("cost", int),
                                  ("tests", int))}

    def trace(self, accel, threads):
        accel.trace_device(self.o, self.d, self.t0, self.t1, self.any_hit, self.out, threads)

    def hits(self):
        return make_hits(**{k: a.numpy().copy() for k, a in self.out.items()})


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
        for label, params in variants_for(kind, args.variants, args.only):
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
    return result


def safe(name):
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in os.path.splitext(name)[0])


def git_commit():
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip() or None
    except OSError:
        return None


# ====================================================================== the multi-view protocol

RAY_TYPES = ("primary", "shadow", "diffuse")
FULL = dict(views=8, width=256, height=192, repeats=5, build_repeats=3, variants=True)
QUICK = dict(views=2, width=64, height=48, repeats=2, build_repeats=1, variants=False)
FOV = 60.0
UP = (0.0, 1.0, 0.0)
# interior eyes: a random point of the central box, accepted when it sees the room (enclosed, front
# faces, not inside furniture)
EYE_BOX = (0.1, 0.9)
EYE_PROBE_RAYS = 64
EYE_MIN_HIT_FRACTION = 0.5
EYE_MIN_FRONT_FRACTION = 0.5
EYE_MIN_MEDIAN_DISTANCE = 0.05  # x scene diagonal
EYE_TRIES = 64
INTERIOR_ELEVATION_DEG = 30.0
# orbit views: sin(elevation) uniform in this range (y up); the largest extent fits the view, x 1.1
ORBIT_SIN_ELEVATION = (-0.5, 0.9)
ORBIT_FRAMING = 1.1
# scope of the targets of issue 10
TARGET_MIN_TRIS = 10_000
BUILD_TARGET_MIN_TRIS = 300_000


def git_dirty():
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                             text=True, cwd=os.path.dirname(os.path.abspath(__file__))).stdout
        return bool(out.strip())
    except OSError:
        return None


def view_bench_parser(doc, scenes):
    """The command line every per-view bench script shares (bench/packets.py, bench/bv_kinds.py,
    bench/ray_classification.py); the script adds its own options."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=scenes)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None, help="JSON file (a .md of the tables beside it)")
    return ap


def run_view_bench(script, argv, args, bench_scene, markdown, kernels=None):
    """A per-view bench script's run on --device, with its ``kernels`` module (if any) compiled there
    first so that no timing includes the compile: the record (command, Warp version, commit and
    whether the tree was dirty, date, ray settings, device, load average), ``bench_scene(spec, args,
    device)`` per --scenes entry, its ``markdown(record)`` printed and, with --out, the JSON and the
    .md beside it."""
    device = wp.get_device(args.device)
    if kernels is not None:
        wp.load_module(kernels, device=device)
    result = {"command": f"python bench/{script} " + " ".join(argv if argv is not None else sys.argv[1:]),
              "warp": wp.config.version, "commit": git_commit(), "commit_dirty": git_dirty(),
              "date": time.strftime("%Y-%m-%d %H:%M"),
              "width": args.width, "height": args.height, "views": args.views, "repeats": args.repeats,
              "seed": args.seed, "device": str(device), "loadavg": list(os.getloadavg()), "scenes": []}
    for spec in args.scenes:
        result["scenes"].append(bench_scene(spec, args, device))
    md = markdown(result)
    print(md)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1, default=float)
        with open(os.path.splitext(args.out)[0] + ".md", "w") as f:
            f.write(md)
    return result


def view_bench_markdown(result, traced, tables, timing_note="", remarks=""):
    """A per-view bench script's markdown: the run_view_bench record's command as a code block, a
    paragraph on the record (device, Warp, commit and whether the tree was dirty, date, what was
    ``traced`` on one host thread, views, seed, repeats, the load average with ``timing_note`` ending
    its parentheses, then the script's own ``remarks``), then the script's ``tables`` (lines)."""
    r = result
    paragraph = (f"Device `{r['device']}`, Warp {r['warp']}, commit {r['commit']}"
                 f"{' (uncommitted changes)' if r.get('commit_dirty') else ''}, {r['date']}. "
                 f"One host thread, {traced}, {r['views']} views per scene (seed {r['seed']}), median of "
                 f"{r['repeats']}; load average at start {r['loadavg'][0]:.2f} (2 cores shared: timings are "
                 f"under load{timing_note}).")
    lines = ["```", r["command"], "```", "", paragraph + (" " + remarks if remarks else ""), ""] + list(tables)
    return "\n".join(lines) + "\n"


def views_by_ray_set(result, ray_sets=("primary", "shadow")):
    """(scene record, ray set, that set's entries of the scene's views, their total rays) for every
    scene of a run_view_bench record and every ray set that at least one of its views measured."""
    for sc in result["scenes"]:
        for s in ray_sets:
            views = [v[s] for v in sc["views"] if s in v]
            if views:
                yield sc, s, views, sum(v["rays"] for v in views)


def geomean(xs):
    xs = [float(x) for x in xs if x is not None and x > 0 and math.isfinite(x)]
    return math.exp(sum(math.log(x) for x in xs) / len(xs)) if xs else None


def _py(x):
    """numpy scalars/arrays -> plain Python for JSON."""
    if isinstance(x, dict):
        return {k: _py(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_py(v) for v in x]
    if isinstance(x, np.ndarray):
        return _py(x.tolist())
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


# ---------------------------------------------------------------------- scene class


def view_seed(seed, index):
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0] % (2**31 - 1))


def _box(scene):
    lo, hi = (b.astype(np.float64) for b in scene.bounds)
    return lo, hi, 0.5 * (lo + hi), max(float(np.linalg.norm(hi - lo)), 1e-30)


def _direction(azimuth, elevation):
    """Unit vector, y up."""
    ce = math.cos(elevation)
    return np.array([ce * math.cos(azimuth), math.sin(elevation), ce * math.sin(azimuth)])


def orbit_view(scene, rng, aspect):
    lo, hi, c, diag = _box(scene)
    half = math.radians(FOV) / 2.0
    half = min(half, math.atan(math.tan(half) * aspect))
    # the sphere around the box's largest extent fits the narrower field of view: the object fills
    # the picture from every direction (the box-diagonal sphere would leave ~90 % of a scan's rays
    # missing); a box corner may leave the picture
    radius = 0.5 * float(np.max(hi - lo))
    dist = ORBIT_FRAMING * max(radius, 1e-30) / math.sin(half)
    az = rng.uniform(0.0, 2.0 * math.pi)
    el = math.asin(rng.uniform(*ORBIT_SIN_ELEVATION))
    eye = c + dist * _direction(az, el)
    return eye, c, {"azimuth_deg": math.degrees(az), "elevation_deg": math.degrees(el), "distance": dist}


def interior_view(scene, rng, ref):
    """A random eye in the central box that sees the room: probe rays from it must hit mostly
    (>= EYE_MIN_HIT_FRACTION), see front faces mostly (not inside a closed object) and not all end
    close by (median hit distance >= EYE_MIN_MEDIAN_DISTANCE x diagonal: not inside furniture). The
    first accepted candidate of EYE_TRIES is taken (else the best one); then a random direction."""
    lo, hi, c, diag = _box(scene)
    tv = scene.tri_vertices
    best = None
    for attempt in range(EYE_TRIES):
        eye = lo + (hi - lo) * rng.uniform(*EYE_BOX, size=3)
        d = _unit_dirs(rng, EYE_PROBE_RAYS).astype(np.float32)
        h = ref.trace(np.repeat(eye[None].astype(np.float32), EYE_PROBE_RAYS, axis=0), d)
        hit = h.prim >= 0
        frac = float(hit.mean())
        front, med = 0.0, 0.0
        if hit.any():
            t3 = tv[h.prim[hit]].astype(np.float64)
            n = np.cross(t3[:, 1] - t3[:, 0], t3[:, 2] - t3[:, 0])
            front = float(np.mean(np.einsum("ij,ij->i", n, d[hit].astype(np.float64)) < 0.0))
            med = float(np.median(h.t[hit])) / diag
        sees = frac >= EYE_MIN_HIT_FRACTION and front >= EYE_MIN_FRONT_FRACTION
        ok = sees and med >= EYE_MIN_MEDIAN_DISTANCE
        score = (ok, sees, med)
        if best is None or score > best[0]:
            best = (score, eye, frac, front, med, attempt)
        if ok:
            break
    score, eye, frac, front, med, attempt = best
    az = rng.uniform(0.0, 2.0 * math.pi)
    el = math.radians(rng.uniform(-INTERIOR_ELEVATION_DEG, INTERIOR_ELEVATION_DEG))
    target = eye + diag * _direction(az, el)
    return eye, target, {"azimuth_deg": math.degrees(az), "elevation_deg": math.degrees(el),
                         "probe_hit_fraction": frac, "probe_front_fraction": front,
                         "probe_median_distance_rel": med, "probe_tries": attempt + 1, "probe_accepted": bool(score[0])}


class View:
    """One seeded camera: its three ray sets and the correctness reference's hits on them."""

    def __init__(self, index, seed, meta, sets, refs):
        self.index, self.seed, self.meta, self.sets, self.refs = index, seed, meta, sets, refs


def make_views(scene, scene_class, k, seed, width, height, device, ref):
    """K seeded views of ``scene`` (``ref``: the correctness reference, warp_mesh 'exact', which also
    proposes the primary hits the secondary rays start from). Deterministic by seed."""
    views = []
    interior = scene_class == "interior"
    light = R.default_light(scene, inside=interior)
    for i in range(k):
        vs = view_seed(seed, i)
        rng = np.random.default_rng(vs)
        if interior:
            eye, target, how = interior_view(scene, rng, ref)
        else:
            eye, target, how = orbit_view(scene, rng, width / height)
        o, d = R.camera_rays(scene, width, height, eye=eye, target=target, up=UP, fov=FOV, device=device)
        prim = ref.trace(o, d)
        so, sd, stmax, _ = R.shadow_rays(scene, prim, o, d, light=light, device=device)
        do, dd, _ = R.diffuse_rays(scene, prim, o, d, seed=vs, device=device)
        sets = {"primary": RaySet("primary", o, d, None, False, device),
                "shadow": RaySet("shadow", so, sd, stmax, True, device),
                "diffuse": RaySet("diffuse", do, dd, None, False, device)}
        refs = {"primary": prim,
                "shadow": ref.trace(so, sd, tmin=0.0, tmax=stmax, any_hit=True) if len(so) else None,
                "diffuse": ref.trace(do, dd) if len(do) else None}
        meta = {"index": i, "seed": vs, "kind": "inside" if interior else "orbit", "eye": eye, "target": target,
                "up": list(UP), "fov_deg": FOV, "light": light, **how,
                "rays": {n: sets[n].n for n in RAY_TYPES},
                "primary_hit_fraction": float(np.mean(prim.prim != -1))}
        views.append(View(i, vs, _py(meta), sets, refs))
    return views


# ---------------------------------------------------------------------- rows: tracers and timing


class AccelTracer:
    def __init__(self, accel):
        self.accel = accel

    def prepare(self, rs, threads):
        return None

    def run(self, rs, state, threads):
        rs.trace(self.accel, threads)

    def hits(self, rs):
        return rs.hits()


class PeerTracer:
    """A peer library (bench/peers.py) behind the same interface."""

    def __init__(self, peer):
        self.peer = peer

    def prepare(self, rs, threads):
        return self.peer.prepare(rs, threads)

    def run(self, rs, state, threads):
        self.peer.trace_prepared(rs, state)

    def hits(self, rs):
        return self.peer.hits(rs, make_hits)


def time_runs(tracer, rs, threads, repeats):
    times = []
    for _ in range(repeats):
        state = tracer.prepare(rs, threads)
        t0 = time.perf_counter()
        tracer.run(rs, state, threads)
        times.append(time.perf_counter() - t0)
    return times


def warm_up(tracer, views, modes):
    """One trace per ray type and thread count (kernel load, caches, pools), never timed."""
    for name in RAY_TYPES:
        rs = next((v.sets[name] for v in views if v.sets[name].n), None)
        if rs is None:
            continue
        for th in modes:
            tracer.run(rs, tracer.prepare(rs, th), th)


def compare_entry(hits, ref_hits, scene, rs, oracle):
    cmp = wa.compare(hits, ref_hits, scene, rs.o_np, rs.d_np, 0.0, rs.tmax_np, any_hit=rs.any_hit, oracle=oracle)
    e = _py(cmp.as_dict())
    e["ours_wrong_rays"] = list(cmp.ours_wrong_rays[:10])
    e["ref_wrong_rays"] = list(cmp.ref_wrong_rays[:10])
    e["disagree_rays"] = list(cmp.disagree_rays[:10])
    return e


def measure(tracer, views, modes, repeats, scene, oracle, keep_panel=False):
    """Times and checks one row on every view: {ray type: [per-view entry]}, and the view-0 primary
    hits (for the PNG) when keep_panel."""
    warm_up(tracer, views, modes)
    per = {name: [] for name in RAY_TYPES}
    panel_hits = None
    for v in views:
        for name in RAY_TYPES:
            rs = v.sets[name]
            e = {"n": rs.n}
            if rs.n:
                ts = time_runs(tracer, rs, 1, repeats)
                e["times_1t"] = ts
                e["seconds_1t"] = statistics.median(ts)
                hits = tracer.hits(rs)
                tests = hits.tests if getattr(hits, "tests", None) is not None else np.zeros_like(hits.cost)
                e["visits_sum"] = int(hits.cost.sum() - tests.sum())
                e["tests_sum"] = int(tests.sum())
                e["hit_rays"] = int((hits.prim != -1).sum())
                if v.refs[name] is not None and oracle is not None:
                    e["compare"] = compare_entry(hits, v.refs[name], scene, rs, oracle)
                if keep_panel and v.index == 0 and name == "primary":
                    panel_hits = hits
                for th in modes[1:]:
                    tt = time_runs(tracer, rs, th, repeats)
                    e[f"times_{th}t"] = tt
                    e[f"seconds_{th}t"] = statistics.median(tt)
            per[name].append(e)
    return per, panel_hits


CMP_SUM = ("rays", "hits", "ref_hits", "hit_miss", "t_diff", "prim_ties", "ours_wrong", "ref_wrong", "ambiguous")


def aggregate(per, ref_per, modes):
    """Per ray type: pooled MRay/s, ns per ray, counters; per-view and geomean/worst ratios to the
    speed reference (ref_per: its per-view entries)."""
    rays = {}
    for name in RAY_TYPES:
        views = per[name]
        live = [i for i, e in enumerate(views) if e["n"] and "seconds_1t" in e]
        n = sum(views[i]["n"] for i in live)
        out = {"n": n, "views": views}
        for th in modes:
            key = f"seconds_{th}t"
            total = sum(views[i][key] for i in live)
            out[f"mrays_{th}t"] = n / total / 1e6 if total > 0 else None
            ratios = []
            for i in live:
                e = views[i]
                e[f"mrays_{th}t"] = e["n"] / e[key] / 1e6
                r = ref_per[name][i].get(key) if ref_per is not None else None
                e[f"ratio_{th}t"] = r / e[key] if r else None
                ratios.append(e[f"ratio_{th}t"])
            ok = [(r, i) for r, i in zip(ratios, live) if r is not None]
            out[f"ratio_{th}t"] = geomean([r for r, _ in ok])
            out[f"ratio_worst_{th}t"] = min(ok)[0] if ok else None
            out[f"worst_view_{th}t"] = min(ok)[1] if ok else None
        total1 = sum(views[i]["seconds_1t"] for i in live)
        out["ns_per_ray_1t"] = total1 / n * 1e9 if n else None
        vis = sum(views[i]["visits_sum"] for i in live)
        tst = sum(views[i]["tests_sum"] for i in live)
        out["visits_per_ray"] = vis / n if n else None
        out["tests_per_ray"] = tst / n if n else None
        out["mean_cost"] = (vis + tst) / n if n else None
        out["ns_per_visit"] = total1 * 1e9 / (vis + tst) if (vis + tst) > 0 else None
        out["hit_rays"] = sum(views[i]["hit_rays"] for i in live)
        for i in live:
            e = views[i]
            e["visits_per_ray"] = e["visits_sum"] / e["n"]
            e["tests_per_ray"] = e["tests_sum"] / e["n"]
        cmps = [views[i]["compare"] for i in live if "compare" in views[i]]
        if cmps:
            c = {k: sum(x[k] for x in cmps) for k in CMP_SUM}
            c["max_abs_dt"] = max(x["max_abs_dt"] for x in cmps)
            c["ours_wrong_rays"] = [[i, r] for i in live if "compare" in views[i]
                                    for r in views[i]["compare"]["ours_wrong_rays"]][:20]
            c["ref_wrong_rays"] = [[i, r] for i in live if "compare" in views[i]
                                   for r in views[i]["compare"]["ref_wrong_rays"]][:20]
            out["compare"] = c
        rays[name] = out
    return rays


def row_specs(kinds, with_variants, only=None):
    """(kind, label, params, role) in measuring order after the speed reference."""
    specs = []
    for kind in kinds:
        if kind == "warp_mesh":
            specs.append(("warp_mesh", "default", {}, "correctness reference"))
            continue
        for label, params in variants_for(kind, with_variants, only):
            specs.append((kind, label, params, None))
    return specs


def speed_reference_params(choice):
    """warp_mesh's parameters for the speed reference: interval='warp' (Warp's own calls) when this
    version of warp_mesh has it and choice == 'warp'."""
    if choice == "warp" and "interval" in wa.accel._REGISTRY["warp_mesh"].defaults():
        return {"interval": "warp"}
    return {}


def build_row(scene, kind, params, build_repeats, device):
    builds, accel = [], None
    for _ in range(build_repeats):
        accel = None  # the previous build is freed before the next one
        accel = wa.build(scene, kind, device=device, **params)
        builds.append(accel.stats["build_seconds"])
    return accel, builds


def stats_of(accel):
    return _py({k: v for k, v in accel.stats.items() if isinstance(v, (int, float, str, dict, list, bool))})


def bench_scene_views(scene, args, device, embree):
    """The multi-view protocol on one scene: a dict ready for JSON."""
    t_scene = time.perf_counter()
    ref = wa.build(scene, "warp_mesh", device=device)  # correctness reference (and ray proposer)
    cls = classify(scene, ref)
    log(f"== {scene.name}: {scene.num_triangles:,} triangles, {cls['class']} ({cls['source']}; rule: hits "
        f"{cls['rule_hit_fraction']:.2f}, front {cls['rule_front_fraction']:.2f} -> {cls['rule_class']}), "
        f"{args.views} views, device {device}")
    views = make_views(scene, cls["class"], args.views, args.seed, args.width, args.height, device, ref)
    oracle = wa.Oracle(scene)
    all_threads, modes = thread_modes(device)
    kinds = list(args.kinds or wa.kinds())
    kinds = [k for k in kinds if k != "brute_force" or scene.num_triangles <= BRUTE_FORCE_MAX_TRIS]
    if "warp_mesh" not in kinds:
        kinds = ["warp_mesh"] + kinds
    sp = speed_reference_params(args.speed_ref)
    sp_label = " ".join(f"{k}={v}" for k, v in sp.items()) or "default"

    # the speed reference first (and again last); then every row
    log(f"  warp_mesh [{sp_label}] (speed reference) ...")
    sp_accel, sp_builds = build_row(scene, "warp_mesh", sp, args.build_repeats, device)
    sp_tracer = AccelTracer(sp_accel)
    sp_per, _ = measure(sp_tracer, views, modes, args.repeats, scene, oracle)
    rows, panels = [], []
    specs = row_specs(kinds, args.variants, args.only)
    for kind, label, params, role in specs:
        log(f"  {kind} [{label}] ...")
        try:
            accel, builds = build_row(scene, kind, params, args.build_repeats, device)
        except Exception as e:  # a kind that cannot build this scene is reported, not hidden
            log(f"    build failed: {e!r}")
            rows.append({"kind": kind, "variant": label, "params": params, "role": role, "error": repr(e)})
            continue
        per, ph = measure(AccelTracer(accel), views, modes, args.repeats, scene, oracle,
                          keep_panel=args.png and label == "default")
        rows.append({"kind": kind, "variant": label, "params": params, "role": role,
                     "build_seconds": statistics.median(builds), "build_seconds_all": builds,
                     "memory_bytes": int(accel.stats["memory_bytes"]), "stats": stats_of(accel), "_per": per})
        if ph is not None:
            panels.append((f"{kind} [{label}]", ph))
        del accel
    if embree["available"] and not args.no_embree:
        log("  embree (embreex) ...")
        try:
            from peers import EMBREE_THREADS_NOTE, EmbreeTracer

            peer = EmbreeTracer(scene)
            # one thread: embreex's run() holds the GIL, so Python threads cannot run it concurrently
            per, ph = measure(PeerTracer(peer), views, [1], args.repeats, scene, oracle, keep_panel=args.png)
            rows.append({"kind": "embree", "variant": f"embreex {embree['version']}, robust", "params": {"robust": True},
                         "role": "peer", "build_seconds": peer.build_seconds, "build_seconds_all": [peer.build_seconds],
                         "copy_seconds": peer.copy_seconds,
                         "memory_bytes": None, "stats": {}, "_per": per, "_modes": [1],
                         "notes": [embree["note"], EMBREE_THREADS_NOTE]})
            if ph is not None:
                panels.append(("embree", ph))
            peer.close()
        except Exception as e:
            log(f"    embree failed: {e!r}")
            rows.append({"kind": "embree", "variant": "embreex", "params": {}, "role": "peer", "error": repr(e)})
    # the speed reference again: its per-view time is the median of all its runs (start and end)
    log(f"  warp_mesh [{sp_label}] (speed reference, again) ...")
    end_per, _ = measure(sp_tracer, views, modes, args.repeats, scene, None)
    drift = []
    for name in RAY_TYPES:
        for e, e2 in zip(sp_per[name], end_per[name]):
            if not e["n"]:
                continue
            for th in modes:
                a, b = e[f"times_{th}t"], e2[f"times_{th}t"]
                e[f"drift_{th}t"] = statistics.median(b) / statistics.median(a)
                e[f"times_{th}t"] = a + b
                e[f"seconds_{th}t"] = statistics.median(a + b)
            drift.append(e["drift_1t"])
    sp_row = {"kind": "warp_mesh", "variant": sp_label, "params": sp, "role": "speed reference",
              "build_seconds": statistics.median(sp_builds), "build_seconds_all": sp_builds,
              "memory_bytes": int(sp_accel.stats["memory_bytes"]), "stats": stats_of(sp_accel), "_per": sp_per}
    # the correctness reference first, the speed reference beside it
    pos = next((i for i, r in enumerate(rows) if r.get("role") == "correctness reference"), -1) + 1
    rows.insert(pos, sp_row)
    for r in rows:
        per = r.pop("_per", None)
        if per is not None:
            r["rays"] = aggregate(per, sp_per, r.pop("_modes", modes))
    png = None
    if args.png and panels and args.out:
        v0 = views[0].sets["primary"]
        # one scale for all rows, from the rows that count work (wp.Mesh and Embree report none)
        counted = [np.asarray(h.cost, np.float64).ravel() for _, h in panels if np.asarray(h.cost).any()]
        vmax = max(1.0, float(np.percentile(np.concatenate(counted), 99))) if counted else 1.0
        png = os.path.join(args.out, f"{safe(scene.name)}.png")
        write_png(png, [(lab, shade(scene, h, v0.d_np, args.width, args.height), heat(h.cost, vmax, args.width, args.height),
                         float(h.cost.mean())) for lab, h in panels], args.width, args.height, vmax)
        png = os.path.basename(png)
    res = {"scene": scene.name, "triangles": scene.num_triangles, **_py(cls), "views": [v.meta for v in views],
           "resolution": [args.width, args.height], "threads_all": all_threads, "thread_modes": modes,
           "speed_reference": {"kind": "warp_mesh", "variant": sp_label, "params": sp},
           "reference_drift_1t": {"median": statistics.median(drift) if drift else None,
                                  "min": min(drift) if drift else None, "max": max(drift) if drift else None},
           "rows": _py(rows), "png": png, "seconds": time.perf_counter() - t_scene}
    res["summary"] = summarize_scene(res)
    return res


# ---------------------------------------------------------------------- summary and targets (from JSON data)


def find_row(sc, kind, variant="default"):
    for r in sc["rows"]:
        if r["kind"] == kind and (variant is None or r["variant"] == variant) and "error" not in r:
            return r
    return None


def default_row(sc, kind):
    if kind == "embree":
        return find_row(sc, "embree", None)
    return find_row(sc, kind, "default")


def pair_ratio(a, b, name, th=1):
    """Speed of row a relative to row b on the same views: geomean and worst over views of
    b_seconds / a_seconds."""
    if a is None or b is None:
        return None
    key = f"seconds_{th}t"
    rs = [eb[key] / ea[key] for ea, eb in zip(a["rays"][name]["views"], b["rays"][name]["views"])
          if ea.get(key) and eb.get(key)]
    if not rs:
        return None
    return {"ratio": geomean(rs), "worst": min(rs)}


def our_kinds(sc):
    out = []
    for r in sc["rows"]:
        if r["kind"] not in ("warp_mesh", "embree") and r["variant"] == "default" and "error" not in r:
            out.append(r)
    return out


def fastest(sc, name):
    rows = [r for r in our_kinds(sc) if r["rays"][name].get("ratio_1t")]
    return max(rows, key=lambda r: r["rays"][name]["ratio_1t"]) if rows else None


def errors_of(r):
    c = [e["compare"] for e in r.get("rays", {}).values() if "compare" in e]
    return (sum(x["ours_wrong"] for x in c), sum(x["ref_wrong"] for x in c),
            sum(x["hit_miss"] + x["t_diff"] for x in c))


def summarize_scene(sc):
    emb = default_row(sc, "embree")
    two = default_row(sc, "two_level_grid")
    out = {"rows": [], "fastest": {}}
    for r in our_kinds(sc) + ([emb] if emb else []):
        s = {"kind": r["kind"], "variant": r["variant"]}
        for name in RAY_TYPES:
            e = r["rays"][name]
            s[name] = {"ratio": e.get("ratio_1t"), "worst": e.get("ratio_worst_1t"), "mrays_1t": e.get("mrays_1t"),
                       "ns_per_ray": e.get("ns_per_ray_1t"), "ns_per_visit": e.get("ns_per_visit"),
                       "visits_per_ray": e.get("visits_per_ray"), "tests_per_ray": e.get("tests_per_ray")}
            th = sc["threads_all"]
            s[name][f"mrays_{th}t"] = e.get(f"mrays_{th}t")
            s[name][f"ratio_{th}t"] = e.get(f"ratio_{th}t")
            s[name]["vs_embree"] = pair_ratio(r, emb, name) if emb is not None and r is not emb else None
        s["vs_two_level"] = pair_ratio(r, two, "primary") if r["kind"] == "irregular_grid" else None
        s["errors_ours"], s["errors_ref"], s["disagreements"] = errors_of(r)
        out["rows"].append(s)
    for name in RAY_TYPES:
        f = fastest(sc, name)
        out["fastest"][name] = None if f is None else {
            "kind": f["kind"], "ratio": f["rays"][name]["ratio_1t"],
            "vs_embree": pair_ratio(f, emb, name) if emb is not None else None}
    return out


def _t(value, need, figure, higher=True):
    if value is None:
        return {"value": None, "need": need, "met": None, "figure": figure or "not measured"}
    met = value >= need if higher else value <= need
    return {"value": value, "need": need, "met": bool(met), "figure": figure}


def x(v):
    return "-" if v is None else f"{fmt(v)}x"


TARGETS = [
    ("fastest_primary", "fastest ≥ 1.5x wp.Mesh, primary"),
    ("fastest_diffuse", "fastest ≥ 1.5x, diffuse"),
    ("irregular_primary", "irregular ≥ 1.3x, primary"),
    ("irregular_vs_two_level", "irregular ≥ 1.4x two-level, primary"),
    ("bvh_closest", "bvh ≥ 1.5x closest-hit (primary, diffuse)"),
    ("bvh_any", "bvh ≥ 1.5x any-hit (shadow)"),
    ("kdtree", "kd-tree ≥ 1.0x (primary, shadow, diffuse)"),
    ("irregular_ns_per_visit", "irregular ns/visit ≤ 1.5x two-level's (primary)"),
    ("builds", f"builds (≥ {BUILD_TARGET_MIN_TRIS // 1000}K tris, all threads): irregular, kd ≤ 3x, bvh ≤ 1.5x wp.Mesh"),
]


def scene_targets(sc):
    def ratio(kind, name):
        r = default_row(sc, kind)
        return None if r is None else r["rays"][name].get("ratio_1t")

    t = {}
    for name, key in (("primary", "fastest_primary"), ("diffuse", "fastest_diffuse")):
        f = fastest(sc, name)
        t[key] = _t(f and f["rays"][name]["ratio_1t"], 1.5,
                    f and f"{f['kind']} {x(f['rays'][name]['ratio_1t'])}")
    v = ratio("irregular_grid", "primary")
    t["irregular_primary"] = _t(v, 1.3, v and x(v))
    pr = pair_ratio(default_row(sc, "irregular_grid"), default_row(sc, "two_level_grid"), "primary")
    t["irregular_vs_two_level"] = _t(pr and pr["ratio"], 1.4, pr and x(pr["ratio"]))
    p, d, s = ratio("bvh", "primary"), ratio("bvh", "diffuse"), ratio("bvh", "shadow")
    t["bvh_closest"] = _t(None if p is None or d is None else min(p, d), 1.5,
                          None if p is None or d is None else f"p {x(p)}, d {x(d)}")
    t["bvh_any"] = _t(s, 1.5, s and x(s))
    ks = [ratio("kdtree", n) for n in RAY_TYPES]
    t["kdtree"] = _t(None if None in ks else min(ks), 1.0, None if None in ks else "/".join(x(k) for k in ks))
    irr, two = default_row(sc, "irregular_grid"), default_row(sc, "two_level_grid")
    ni = irr and irr["rays"]["primary"].get("ns_per_visit")
    nt = two and two["rays"]["primary"].get("ns_per_visit")
    t["irregular_ns_per_visit"] = _t(ni / nt if ni and nt else None, 1.5,
                                     f"{fmt(ni)} vs {fmt(nt)} ns = {x(ni / nt)}" if ni and nt else None, higher=False)
    if sc["triangles"] >= BUILD_TARGET_MIN_TRIS:
        wm = default_row(sc, "warp_mesh")
        parts, worst, met = [], [], True
        for kind, need, short in (("irregular_grid", 3.0, "irr"), ("kdtree", 3.0, "kd"), ("bvh", 1.5, "bvh")):
            r = default_row(sc, kind)
            if r is None or wm is None or not wm["build_seconds"]:
                parts.append(f"{short} -")
                met = None if met is not False else False
                continue
            q = r["build_seconds"] / wm["build_seconds"]
            parts.append(f"{short} {x(q)}")
            worst.append(q / need)
            if q > need:
                met = False
        t["builds"] = {"value": max(worst) if worst else None, "need": 1.0, "met": met if worst else None,
                       "figure": ", ".join(parts)}
    else:
        t["builds"] = {"value": None, "need": None, "met": None, "figure": "out of scope"}
    return t


def evaluate_targets(result):
    scenes = [sc for sc in result["scenes"] if sc["triangles"] >= TARGET_MIN_TRIS]
    per_scene = {sc["scene"]: scene_targets(sc) for sc in scenes}
    summary = {}
    for key, _ in TARGETS:
        vals = [per_scene[s][key]["met"] for s in per_scene if per_scene[s][key]["met"] is not None]
        summary[key] = {"met": sum(vals), "of": len(vals)}
    emb = {}
    for name in RAY_TYPES:
        vs = []
        for sc in scenes:
            f = sc["summary"]["fastest"][name]
            if f and f["vs_embree"]:
                vs.append(f["vs_embree"]["ratio"])
        g = geomean(vs)
        emb[name] = {"value": g, "scenes": len(vs), "need": 0.6, "met": None if g is None else bool(g >= 0.6)}
    return {"scope_min_triangles": TARGET_MIN_TRIS, "build_scope_min_triangles": BUILD_TARGET_MIN_TRIS,
            "excluded": [{"scene": sc["scene"], "triangles": sc["triangles"]} for sc in result["scenes"]
                         if sc["triangles"] < TARGET_MIN_TRIS],
            "per_scene": per_scene, "summary": summary, "vs_embree": emb}


# ---------------------------------------------------------------------- Markdown (from the JSON only)


def fmt(v):
    """The one number format: ints as they are, floats to 3 significant digits."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    v = float(v)
    if not math.isfinite(v):
        return "inf" if v > 0 else ("-inf" if v < 0 else "nan")
    if v == 0:
        return "0"
    if abs(v) >= 1000:
        return f"{v:.0f}"
    return f"{v:.3g}"


def _gw(d):
    """'1.23x (0.91x)': geomean over views (worst view)."""
    if not d or d.get("ratio") is None:
        return "-"
    return f"{x(d['ratio'])} ({x(d['worst'])})"


def _slash(vals):
    return "/".join(fmt(v) for v in vals)


def _status(t):
    if t["met"] is None:
        return t["figure"] if t["figure"] else "-"
    return f"{t['figure']} {'met' if t['met'] else '**missed**'}"


def markdown(result, summary_only=False):
    """The results as markdown, from the JSON alone; ``summary_only``: without the per-scene tables
    (what the README shows)."""
    meta = result["meta"]
    p = meta["protocol"]
    th = meta["threads_all"]
    L = ["```", meta["command"], "```", ""]
    emb = meta["embree"]
    L.append(f"Device `{meta['device']}` ({meta['cpu']}, {meta['cpu_cores']} cores), Warp {meta['warp']}, commit "
             f"{meta['commit']}{' (uncommitted changes)' if meta.get('commit_dirty') else ''}, {meta['date']}. "
             f"Every scene from {p['views']} seeded views (seed {p['seed']}; interiors: random eyes inside, objects: "
             f"orbit views), {p['width']}x{p['height']} primary rays per view plus the shadow (any-hit) and "
             f"diffuse rays of their hits; median of {p['repeats']} timed traces after a warm-up; one thread unless "
             f"marked {th}T. Ratios are to wp.Mesh (`warp_mesh {p['speed_reference']}`) on the same rays in the same "
             f"run: per view, then the geometric mean over views, the worst view in brackets. ns/visit = ns per "
             f"ray / (node or cell visits + triangle tests). Errors: oracle-confirmed wrong results of the row / of "
             f"`warp_mesh` (exact interval) among the rays where they disagree.")
    L.append("")
    if emb["available"]:
        L.append(f"Embree: embreex {emb['version']} (Embree 4, robust scene flag), {emb['note']}; "
                 f"{emb['threads_note']}. Its build time is Embree's BVH build (rtcCommitScene, all threads), "
                 f"without the binding's Python-level copy of the mesh; its memory is not exposed.")
    else:
        L.append(f"Embree row omitted: {emb['note']}.")
    L.append("")
    # ---- summary
    L.append("**Summary** (default variant of every kind)")
    L.append("")
    hdr = ["scene", "kind", "primary ×wp.Mesh", "shadow ×wp.Mesh", "diffuse ×wp.Mesh", "irregular ×two-level",
           "ns/visit p/s/d", "visits+tests /ray p", "×Embree p/s/d", f"primary {th}T MRay/s", "errors ours/ref"]
    L += ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    for sc in result["scenes"]:
        first = True
        for s in sc["summary"]["rows"]:
            name = f"{sc['scene']} ({sc['class']})" if first else ""
            first = False
            ve = [s[n]["vs_embree"]["ratio"] if s[n]["vs_embree"] else None for n in RAY_TYPES]
            vt = (s["primary"]["visits_per_ray"] or 0) + (s["primary"]["tests_per_ray"] or 0)
            L.append("| " + " | ".join([
                name, s["kind"], _gw(s["primary"]), _gw(s["shadow"]), _gw(s["diffuse"]), _gw(s["vs_two_level"]),
                _slash([s[n]["ns_per_visit"] for n in RAY_TYPES]), fmt(vt) if s["kind"] != "embree" else "-",
                "-" if s["kind"] == "embree" else "/".join(x(v) for v in ve),
                fmt(s["primary"].get(f"mrays_{th}t")), f"{s['errors_ours']}/{s['errors_ref']}"]) + " |")
    L.append("")
    # ---- targets
    tg = result["targets"]
    L.append(f"**Targets of issue 10, as measured** (default variants, one thread, geomean over views; scenes with "
             f"≥ {tg['scope_min_triangles']:,} triangles; builds: scenes with ≥ {tg['build_scope_min_triangles']:,})")
    L.append("")
    if tg["per_scene"]:
        L += ["| scene | " + " | ".join(t for _, t in TARGETS) + " |", "|" + "---|" * (len(TARGETS) + 1)]
        for scn, t in tg["per_scene"].items():
            L.append(f"| {scn} | " + " | ".join(_status(t[k]) for k, _ in TARGETS) + " |")
        L.append("| **met** | " + " | ".join(f"{tg['summary'][k]['met']}/{tg['summary'][k]['of']}"
                                            for k, _ in TARGETS) + " |")
    else:
        L.append(f"No scene with ≥ {tg['scope_min_triangles']:,} triangles was measured.")
    L.append("")
    ve = tg["vs_embree"]
    if any(v["value"] is not None for v in ve.values()):
        parts = [f"{n} {x(ve[n]['value'])} {'met' if ve[n]['met'] else '**missed**'}" for n in RAY_TYPES
                 if ve[n]["value"] is not None]
        L.append(f"Fastest structure vs Embree (one thread, ≥ 0.6x, geomean over {ve['primary']['scenes']} scenes): "
                 + ", ".join(parts) + ".")
    else:
        L.append("Fastest structure vs Embree (≥ 0.6x): not measured (no Embree row, or no scene in scope).")
    if tg["excluded"]:
        L.append("Below the targets' scope: " + ", ".join(f"{e['scene']} ({e['triangles']:,} triangles)"
                                                      for e in tg["excluded"]) + ".")
    L.append("")
    if summary_only:
        return "\n".join(L) + "\n"
    # ---- per scene
    for sc in result["scenes"]:
        nv = len(sc["views"])
        nr = {n: sum(v["rays"][n] for v in sc["views"]) for n in RAY_TYPES}
        hf = [v["primary_hit_fraction"] for v in sc["views"]]
        dr = sc["reference_drift_1t"]
        L.append(f"**{sc['scene']}** ({sc['triangles']:,} triangles; {sc['class']} from the {sc['source']}, geometric "
                 f"rule: hits {fmt(sc['rule_hit_fraction'])}, front faces {fmt(sc['rule_front_fraction'])} → "
                 f"{sc['rule_class']}; {nv} "
                 f"{'inside' if sc['class'] == 'interior' else 'orbit'} views, {nr['primary']:,} primary / "
                 f"{nr['shadow']:,} shadow / {nr['diffuse']:,} diffuse rays, primary hit fraction "
                 f"{fmt(min(hf))}–{fmt(max(hf))}; speed-reference drift end/start {fmt(dr['median'])} "
                 f"[{fmt(dr['min'])}, {fmt(dr['max'])}])")
        L.append("")
        hdr = ["kind", "variant", "build s", "MiB", "primary MRay/s (×gm, worst)", "shadow", "diffuse",
               f"{th}T MRay/s p/s/d", f"{th}T ×gm p", "ns/ray p/s/d", "visits/ray p/s/d", "tests/ray p/s/d",
               "ns/visit p/s/d", "disagree p/s/d", "errors ours/ref"]
        L += ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
        for r in sc["rows"]:
            variant = r["variant"] + (f" ({r['role']})" if r.get("role") in ("speed reference", "correctness reference")
                                      else "")
            if "error" in r:
                L.append(f"| {r['kind']} | {variant} | build failed: {r['error'].splitlines()[0][:80].replace('|', '/')} |"
                         + " |" * (len(hdr) - 3))
                continue
            ry = r["rays"]

            def cell(n):
                e = ry[n]
                return f"{fmt(e['mrays_1t'])} ({x(e['ratio_1t'])}, {x(e['ratio_worst_1t'])})"

            peer = r["kind"] == "embree"
            dis = "/".join(str(ry[n]["compare"]["hit_miss"] + ry[n]["compare"]["t_diff"]) if "compare" in ry[n]
                           else "-" for n in RAY_TYPES)
            ow, rw, _ = errors_of(r)
            L.append("| " + " | ".join([
                r["kind"], variant, f"{r['build_seconds']:.3f}",
                "-" if r["memory_bytes"] is None else f"{r['memory_bytes'] / 2**20:.2f}",
                cell("primary"), cell("shadow"), cell("diffuse"),
                _slash([ry[n].get(f"mrays_{th}t") for n in RAY_TYPES]) if th > 1 else "-",
                x(ry["primary"].get(f"ratio_{th}t")) if th > 1 else "-",
                _slash([ry[n]["ns_per_ray_1t"] for n in RAY_TYPES]),
                "-" if peer else _slash([ry[n]["visits_per_ray"] for n in RAY_TYPES]),
                "-" if peer else _slash([ry[n]["tests_per_ray"] for n in RAY_TYPES]),
                _slash([ry[n]["ns_per_visit"] for n in RAY_TYPES]), dis, f"{ow}/{rw}"]) + " |")
        L.append("")
    return "\n".join(L) + "\n"


# ---------------------------------------------------------------------- CLI


def resolve_scene(spec):
    """A mesh path, a shared-scene name (stem or file name), or a procedural scene name."""
    from warp_accel.scenes.procedural import SCENE_NAMES, make_scene

    if os.path.isfile(spec):
        return wa.load_scene(spec)
    d = wa.scenes_dir()
    for cand in (spec, spec + ".ply"):
        if os.path.isfile(os.path.join(d, cand)):
            return wa.load_scene(os.path.join(d, cand))
    if spec in SCENE_NAMES:
        return make_scene(spec)
    raise SystemExit(f"--scene {spec!r}: not a file, not a scene in {d}, not a procedural scene ({', '.join(SCENE_NAMES)})")


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", action="append", help="mesh file, shared-scene name or procedural scene (repeatable)")
    ap.add_argument("--shared", action="store_true", help="every .ply in the shared scenes directory")
    ap.add_argument("--report", action="store_true", help="alias of --shared with the default scene too")
    ap.add_argument("--kinds", nargs="*", help="kinds to run (default: all; brute_force only on small scenes; "
                                               "warp_mesh always)")
    ap.add_argument("--quick", action="store_true", help=f"CI-sized preset {QUICK}")
    ap.add_argument("--views", type=int, help=f"seeded views per scene (default {FULL['views']}, --quick {QUICK['views']})")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int)
    ap.add_argument("--height", type=int)
    ap.add_argument("--repeats", type=int)
    ap.add_argument("--build-repeats", type=int)
    ap.add_argument("--variants", dest="variants", action="store_true", default=None,
                    help="non-default variants too (default without --quick)")
    ap.add_argument("--no-variants", dest="variants", action="store_false")
    ap.add_argument("--only", nargs="+", metavar="LABEL", help="with --variants: only these variant labels "
                    "(and the default), e.g. ploc-stackless distance_field")
    ap.add_argument("--speed-ref", choices=("warp", "exact"), default="warp",
                    help="warp_mesh interval of the speed reference (default 'warp': Warp's own calls)")
    ap.add_argument("--no-embree", action="store_true", help="leave out the Embree peer row")
    ap.add_argument("--png", action="store_true", help="a PNG per scene (view 0: shading and cost heatmaps)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="out/bench")
    args = ap.parse_args(argv)
    preset = QUICK if args.quick else FULL
    for k, v in preset.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.kinds:
        args.kinds = [k for s in args.kinds for k in s.split(",") if k]
        unknown = set(args.kinds) - set(wa.kinds())
        if unknown:
            raise SystemExit(f"--kinds: unknown {sorted(unknown)}; known: {', '.join(wa.kinds())}")
    if args.views < 1:
        raise SystemExit("--views must be >= 1")
    return args


def main(argv=None, scenes=None):
    """The CLI. ``scenes`` (a list of wa.Scene) replaces the scenes the command line names (tests)."""
    argl = list(sys.argv[1:] if argv is None else argv)
    command = "python bench/benchmark.py" + (" " + shlex.join(argl) if argl else "")
    args = parse_args(argl)
    os.makedirs(args.out, exist_ok=True)
    from warp_accel.scenes.procedural import default_scene
    from peers import EMBREE_THREADS_NOTE, embree_status

    jobs = list(scenes or [])
    for spec in args.scene or []:
        jobs.append(resolve_scene(spec))
    if scenes is None and (args.shared or args.report):
        d = wa.scenes_dir()
        if not os.path.isdir(d):
            raise SystemExit(f"no scenes directory at {d} (set WARP_ACCEL_SCENES)")
        have = {s.name for s in jobs}
        jobs += [wa.load_scene(os.path.join(d, f)) for f in sorted(os.listdir(d)) if f.endswith(".ply") and f not in have]
    if scenes is None and (not jobs or args.report):
        jobs.insert(0, default_scene())
    ok, ver, note = embree_status()
    if args.no_embree:
        ok, note = False, "left out (--no-embree)"
    embree = {"available": ok, "version": ver, "note": note, "threads_note": EMBREE_THREADS_NOTE}
    dev = wp.get_device(args.device)
    all_threads, _ = thread_modes(args.device)
    result = {"meta": {
        "schema": 2, "command": command, "argv": argl,
        "device": str(dev), "cpu": cpu_model() if dev.is_cpu else dev.name, "cpu_cores": os.cpu_count(),
        "warp": wp.config.version, "commit": git_commit(), "commit_dirty": git_dirty(),
        "python": platform.python_version(), "numpy": np.__version__,
        "date": time.strftime("%Y-%m-%d %H:%M"), "threads_all": all_threads,
        "resolution": [args.width, args.height], "repeats": args.repeats,
        "protocol": {"views": args.views, "seed": args.seed, "width": args.width, "height": args.height,
                     "fov_deg": FOV, "up": list(UP), "repeats": args.repeats, "build_repeats": args.build_repeats,
                     "variants": args.variants, "only": args.only, "quick": args.quick,
                     "speed_reference": " ".join(f"{k}={v}" for k, v in speed_reference_params(args.speed_ref).items())
                     or "default", "correctness_reference": "warp_mesh default (interval exact)",
                     "classify_min_hit_fraction": CLASSIFY_MIN_HIT_FRACTION,
                     "interior_front_fraction": INTERIOR_FRONT_FRACTION, "orbit_sin_elevation": list(ORBIT_SIN_ELEVATION),
                     "interior_elevation_deg": INTERIOR_ELEVATION_DEG, "eye_min_hit_fraction": EYE_MIN_HIT_FRACTION,
                     "eye_min_front_fraction": EYE_MIN_FRONT_FRACTION,
                     "eye_min_median_distance_rel": EYE_MIN_MEDIAN_DISTANCE},
        "embree": embree, "kinds": list(args.kinds or wa.kinds())},
        "scenes": []}
    t0 = time.perf_counter()
    for scene in jobs:
        result["scenes"].append(bench_scene_views(scene, args, args.device, embree))
        result["targets"] = evaluate_targets(result)
        result["meta"]["elapsed_seconds"] = time.perf_counter() - t0
        with open(os.path.join(args.out, "results.json"), "w") as f:  # compact: a full run has ~6K view entries
            json.dump(_py(result), f, separators=(",", ":"))
    with open(os.path.join(args.out, "results.json")) as f:  # the Markdown sees only what the JSON holds
        md = markdown(json.load(f))
    with open(os.path.join(args.out, "results.md"), "w") as f:
        f.write(md)
    print(md)
    log(f"wrote {args.out}/results.json and results.md" + (" and one PNG per scene" if args.png else "")
        + f" in {time.perf_counter() - t0:.0f} s")
    return result


if __name__ == "__main__":
    main()
