"""The comparison report: every kind x scene x ray kind x threads, speed against error, quality sweeps
of the grids, cost heatmaps and dynamic scenes. ``make report`` runs it.

    python bench/report.py [--quick | --tiny] [--device cuda:0] [--out out/report]
    python -m bench.report --quick

Presets: full (every shared scene and every procedural one, all variants), quick (teapot, sponza,
bunny, sphere, room; small images; about 3 minutes on 2 cores), tiny (one small procedural scene,
for the test). Progress goes to stderr. Writes to --out:
  report.json   everything measured, with device, Warp version and commit;
  summary.md    generated from report.json alone (``markdown_from_json``), for the README;
  heatmaps.png  per-pixel cost of every structure on the same view, scenes as rows, kinds as columns;
  <scene>.png   per scene, shaded picture beside the cost heatmap of every row (from benchmark.py);
  sweep_<scene>.png  grid quality sweeps, MRay/s against memory and against build time.

Timing rules are benchmark.py's (kernel compile and a warm-up excluded, ratios to warp_mesh on the same
rays in the same process, median of the repeats). Error figures come from ``wa.compare``: disagreements
with warp_mesh and the oracle-confirmed errors among them. The leak rate is measured on closed meshes
(sphere, room): rays from inside aimed at vertices and edges must hit something; a miss is a leak."""

import argparse
import statistics
import copy
import json
import math
import os
import platform
import subprocess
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
from warp_accel.parallel import default_threads  # noqa: E402
import benchmark as B  # noqa: E402
import dynamic as D  # noqa: E402

SCHEMA_VERSION = 1

# Per preset: which scenes, image size, repeats, what the side studies run on.
# Procedural scenes are (name, kwargs) for scenes.procedural.make_scene.
PRESETS = {
    "full": dict(
        shared=None,  # every .ply in the shared scenes directory
        procedural=[("sphere", {}), ("stadium", {}), ("soup", {}), ("slivers", {}), ("flat", {}), ("room", {})],
        width=160, height=120, repeats=5, build_repeats=2, variants=True,
        tradeoff_scenes=[("sphere", {}), ("room", {})], leak_rays=16384,
        sweep_scenes=["utah_teapot", "dabrovic_sponza"], sweep_values="full",
        dynamic=dict(frames=6, sheet_res=128, copies=16, width=256, height=192, repeats=5, mesh="utah_teapot.ply"),
    ),
    "quick": dict(
        shared=["utah_teapot", "dabrovic_sponza", "stanford_bunny"],
        procedural=[("sphere", {}), ("room", {})],
        width=96, height=72, repeats=3, build_repeats=1, variants=False,
        tradeoff_scenes=[("sphere", {}), ("room", {})], leak_rays=4096,
        sweep_scenes=["utah_teapot"], sweep_values="quick",
        dynamic=dict(frames=4, sheet_res=64, copies=4, width=128, height=96, repeats=5, mesh="utah_teapot.ply"),
    ),
    "tiny": dict(
        shared=[],
        procedural=[("sphere", {"subdivisions": 2})],
        width=24, height=16, repeats=1, build_repeats=1, variants=False,
        tradeoff_scenes=[("sphere", {"subdivisions": 2})], leak_rays=512,
        sweep_scenes=[("sphere", {"subdivisions": 2})], sweep_values="tiny",
        dynamic=dict(frames=2, sheet_res=8, copies=2, width=16, height=12, repeats=1, mesh="cornell_box_original.ply"),
    ),
}

# Grid quality parameters swept (only those a registered kind really has, see sweep_points)
SWEEPS = {
    "full": {
        "uniform_grid": {"density": [0.25, 0.5, 1.0, 2.0, 4.0, 8.0]},
        "two_level_grid": {"top_density": [1 / 64, 1 / 16, 1 / 4], "leaf_density": [0.6, 1.2, 3.0]},
        "irregular_grid": {"top_density": [0.03, 0.12, 0.48], "second_density": [1.2, 2.4, 4.8]},
    },
    "quick": {
        "uniform_grid": {"density": [0.5, 2.0, 8.0]},
        "two_level_grid": {"top_density": [1 / 64, 1 / 4], "leaf_density": [0.6, 3.0]},
        "irregular_grid": {"top_density": [0.03, 0.24], "second_density": [1.2, 4.8]},
    },
    "tiny": {
        "uniform_grid": {"density": [1.0, 4.0]},
        "two_level_grid": {"top_density": [1 / 16], "leaf_density": [0.6, 3.0]},
        "irregular_grid": {"top_density": [0.12], "second_density": [1.2, 4.8]},
    },
}
MERGE_ALPHAS = [0.0, 0.9, 0.995, 1.0]
EXPANSION_PASSES = [0, 1, 2, 3]
CLOSED_SCENES = ("sphere", "room")  # procedural scenes that are closed, watertight by index
TRADEOFF_BRUTE_FORCE_MAX_TRIS = 6000  # the fast test's own leak rate, without a structure around it

log = B.log


# ---------------------------------------------------------------- formatting (the Markdown uses only this)


def fmt(x):
    """The one number format of the summary: ints as they are, floats to 3 significant digits."""
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    x = float(x)
    if not math.isfinite(x):
        return "inf" if x > 0 else ("-inf" if x < 0 else "nan")
    if x == 0:
        return "0"
    if abs(x) >= 1000:
        return f"{x:.0f}"
    return f"{x:.3g}"


def cell(s):
    """Table-safe text."""
    return str(s).replace("|", "/").replace("\n", " ")


# ---------------------------------------------------------------- scenes and rays


def load_jobs(cfg, only=None):
    """(scene, inside) for the preset's shared and procedural scenes; ``only`` filters by name."""
    from warp_accel.scenes.procedural import make_scene

    jobs = []
    d = wa.scenes_dir()
    shared = cfg["shared"]
    if os.path.isdir(d):
        files = sorted(f for f in os.listdir(d) if f.endswith(".ply"))
        if shared is not None:
            files = [f for f in files if os.path.splitext(f)[0] in shared]
        for f in files:
            if only and os.path.splitext(f)[0] not in only:
                continue
            s = wa.load_scene(os.path.join(d, f))
            jobs.append((s, any(h in s.name.lower() for h in B.INTERIOR_HINTS)))
    elif shared is None or shared:
        log(f"no shared scenes at {d} (set WARP_ACCEL_SCENES): procedural scenes only")
    for name, kw in cfg["procedural"]:
        if only and name not in only:
            continue
        s = make_scene(name, **kw)
        # a procedural scene with its own view (room, stadium) is seen through it
        jobs.append((s, None if getattr(s, "view", None) else any(h in name for h in B.INTERIOR_HINTS)))
    return jobs


def scene_by_spec(spec):
    """A sweep/tradeoff scene: a shared-scene stem, or (procedural name, kwargs)."""
    from warp_accel.scenes.procedural import make_scene

    if isinstance(spec, (tuple, list)):
        s = make_scene(spec[0], **spec[1])
        return s, None if getattr(s, "view", None) else False
    path = os.path.join(wa.scenes_dir(), spec + ".ply")
    if not os.path.exists(path):
        return None, None
    s = wa.load_scene(path)
    return s, any(h in s.name.lower() for h in B.INTERIOR_HINTS)


def inside_rays(scene, n, seed=0):
    """Leak test of a closed mesh: origins in the central half of its box (inside the closed shell),
    aimed at its vertices and at points of its edges, where a non-watertight test lets rays through."""
    rng = np.random.default_rng(seed)
    lo, hi = (b.astype(np.float64) for b in scene.bounds)
    c, h = 0.5 * (lo + hi), 0.25 * (hi - lo)
    o = rng.uniform(c - h, c + h, size=(n, 3))
    tv = scene.tri_vertices.astype(np.float64)
    tri = rng.integers(len(tv), size=n)
    e = rng.integers(3, size=n)
    a, b = tv[tri, e], tv[tri, (e + 1) % 3]
    s = rng.uniform(0.0, 1.0, size=(n, 1))
    s[: n // 2] = 0.0  # half exactly at a vertex
    target = (a + s * (b - a)).astype(np.float32).astype(np.float64)
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


# ---------------------------------------------------------------- rows


def summarize_rays(rays):
    """Error figures over a row's ray sets, stored beside them so the Markdown derives nothing."""
    cmps = [e["compare"] for e in rays.values() if "compare" in e]
    if not cmps:
        return dict(disagreements=None, ours_wrong=None, ref_wrong=None, max_abs_dt=None)
    return dict(disagreements=sum(c["hit_miss"] + c["t_diff"] for c in cmps),
                ours_wrong=sum(c["ours_wrong"] for c in cmps),
                ref_wrong=sum(c["ref_wrong"] for c in cmps),
                max_abs_dt=max(c["max_abs_dt"] for c in cmps))


def finish_row(row, scene_name):
    row = dict(row, scene=scene_name)
    if "error" in row:
        row["error_short"] = cell(row["error"].splitlines()[0] if row["error"] else "")[:100]
        return row
    row["memory_mib"] = row["memory_bytes"] / 2**20
    row["pass_seconds"] = row["stats"].get("pass_seconds") or None
    row.update(summarize_rays(row["rays"]))
    return row


def label_of(params):
    return ", ".join(f"{k}={fmt(v) if isinstance(v, float) else v}" for k, v in params.items()) or "default"


def bench_point(scene, kind, params, ray_sets, refs, oracle, args, device):
    """bench_variant with one thread (the stable figure on a shared CPU)."""
    row, _ = B.bench_variant(scene, kind, label_of(params), params, ray_sets, [1], refs, oracle, args, device)
    return row


# ---------------------------------------------------------------- stage 1: every kind x scene


def run_main(cfg, args, data, out, only=None):
    heat_rows = []
    jobs = load_jobs(cfg, only)
    for i, (scene, inside) in enumerate(jobs):
        log(f"[report {time.perf_counter() - args.t0:.0f}s] scene {i + 1}/{len(jobs)}")
        ns = argparse.Namespace(width=cfg["width"], height=cfg["height"], repeats=cfg["repeats"],
                                build_repeats=1 if scene.num_triangles > 200_000 else cfg["build_repeats"],
                                kinds=args.kinds, variants=cfg["variants"], out=out, keep_panels=True,
                                trace_stat=statistics.median)
        res = B.bench_scene(scene, ns, args.device, inside)
        panels = res.pop("panels")
        data["rows"] += [finish_row(r, scene.name) for r in res.pop("rows")]
        res["png"] = os.path.basename(res["png"]) if res["png"] else None
        data["scenes"].append(res)
        # default variants only; a kind that counts no cost (warp_mesh: wp.Mesh does not expose it) is left out
        heat_rows.append((scene.name, [p for p in panels if p[0].endswith("[default]") and p[2].any()]))
        save(data, out)
    if heat_rows and out:
        data["images"]["heatmaps"] = heatmap_grid(heat_rows, cfg["width"], cfg["height"], out)


def heatmap_grid(heat_rows, w, h, out):
    """One row per scene: the shaded view, then the cost heatmap of every kind (same scale per scene)."""
    from PIL import Image, ImageDraw

    kinds = []
    for _, panels in heat_rows:
        for label, *_ in panels:
            k = label.split(" [")[0]
            if k not in kinds:
                kinds.append(k)
    lab = 14
    img = Image.new("RGB", ((len(kinds) + 1) * w, len(heat_rows) * (h + lab) + lab), (40, 40, 40))
    dr = ImageDraw.Draw(img)
    for c, k in enumerate(["shaded"] + kinds):
        dr.text((c * w + 3, 1), k, fill=(255, 255, 255))
    for r, (name, panels) in enumerate(heat_rows):
        y = lab + r * (h + lab)
        if not panels:
            continue
        vmax = float(np.percentile(np.concatenate([p[2] for p in panels]), 99))
        dr.text((3, y + 1), f"{name[:28]} (0..{vmax:.0f})", fill=(255, 255, 255))
        img.paste(Image.fromarray(panels[0][1]).convert("RGB"), (0, y + lab))
        for label, _, cost, _ in panels:
            c = kinds.index(label.split(" [")[0]) + 1
            img.paste(Image.fromarray(B.heat(cost, vmax, w, h)), (c * w, y + lab))
    img.save(os.path.join(out, "heatmaps.png"))
    return "heatmaps.png"


# ---------------------------------------------------------------- stage 2: speed against error


def tradeoff_settings(kinds, n_tris):
    """(group, kind, params) rows; only parameters the registered kinds really have."""
    rows = [("reference", "warp_mesh", {})]
    for kind in kinds:
        if kind == "warp_mesh":
            continue
        if kind == "brute_force" and n_tris > TRADEOFF_BRUTE_FORCE_MAX_TRIS:
            continue
        d = wa.accel._REGISTRY[kind].defaults()
        rows.append(("triangle test", kind, {"triangle_test": "watertight"}))
        rows.append(("triangle test", kind, {"triangle_test": "fast"}))
        if "mailbox" in d:
            rows += [("mailbox", kind, {"mailbox": False}), ("mailbox", kind, {"mailbox": True})]
        if "expansion_passes" in d:
            rows += [("expansion passes", kind, {"expansion_passes": e}) for e in EXPANSION_PASSES]
        if "merge_alpha" in d:
            rows += [("merge alpha", kind, {"merge_alpha": a}) for a in MERGE_ALPHAS]
    return rows


def run_tradeoffs(cfg, args, data):
    kinds = args.kinds or wa.kinds()
    for spec in cfg["tradeoff_scenes"]:
        scene, inside = scene_by_spec(spec)
        closed = spec[0] in CLOSED_SCENES
        log(f"[report {time.perf_counter() - args.t0:.0f}s] speed against error: {scene.name}")
        ray_sets = B.make_rays(scene, cfg["width"], cfg["height"], args.device, inside)
        if closed:
            o, d = inside_rays(scene, cfg["leak_rays"])
            ray_sets.append(B.RaySet("inside", o, d, None, False, args.device))
        ns = argparse.Namespace(width=cfg["width"], height=cfg["height"], repeats=cfg["repeats"],
                                build_repeats=cfg["build_repeats"], trace_stat=statistics.median)
        # brute force is here for its triangle test's leaks, not its speed: one timed trace
        ns_bf = argparse.Namespace(**dict(vars(ns), repeats=1))
        refs, oracle, done = {}, wa.Oracle(scene), {}
        for group, kind, params in tradeoff_settings(kinds, scene.num_triangles):
            full = dict(wa.accel._REGISTRY[kind].defaults(), triangle_test="watertight")
            full.update(params)
            key = (kind, json.dumps(full, sort_keys=True, default=str))
            if key not in done:  # the default setting appears in several groups: measured once
                log(f"  {kind} [{label_of(params)}] ...")
                # triangle_test is the Accel's own argument, the rest are the kind's parameters
                done[key] = bench_point(scene, kind, params, ray_sets, refs, oracle,
                                        ns_bf if kind == "brute_force" else ns, args.device)
            row = done[key]
            rec = {"scene": scene.name, "closed": closed, "group": group, "kind": kind, "label": label_of(params),
                   "params": params}
            if "error" in row:
                rec["error_short"] = cell(row["error"].splitlines()[0])[:100]
                data["tradeoffs"].append(rec)
                continue
            ry = row["rays"]
            rec.update(build_seconds=row["build_seconds"], memory_mib=row["memory_bytes"] / 2**20,
                       primary_mrays_1t=ry["primary"]["mrays_1t"], primary_ratio_1t=ry["primary"]["ratio_1t"],
                       diffuse_mrays_1t=ry["diffuse"]["mrays_1t"], diffuse_ratio_1t=ry["diffuse"]["ratio_1t"],
                       **summarize_rays(ry))
            if closed:
                inside_entry = ry["inside"]
                rec["leak_rays"] = inside_entry["n"] - inside_entry["hit_rays"]
                rec["inside_rays"] = inside_entry["n"]
                rec["leak_rate"] = rec["leak_rays"] / inside_entry["n"]
            else:
                rec["leak_rays"] = rec["inside_rays"] = rec["leak_rate"] = None
            data["tradeoffs"].append(rec)
        save(data, args.out)


# ---------------------------------------------------------------- stage 3: quality sweeps


def sweep_points(values):
    """(kind, params) for the registered kinds whose swept parameters exist."""
    pts = []
    for kind, grid in values.items():
        if kind not in wa.accel._REGISTRY:
            continue
        d = wa.accel._REGISTRY[kind].defaults()
        if not all(p in d for p in grid):
            log(f"  sweep of {kind}: parameters {sorted(set(grid) - set(d))} do not exist, skipped")
            continue
        combos = [{}]
        for p, vs in grid.items():
            combos = [dict(c, **{p: v}) for c in combos for v in vs]
        pts += [(kind, c) for c in combos]
    return pts


def run_sweeps(cfg, args, data):
    values = SWEEPS[cfg["sweep_values"]]
    for spec in cfg["sweep_scenes"]:
        scene, inside = scene_by_spec(spec)
        if scene is None:
            log(f"  sweep scene {spec} not found, skipped")
            continue
        log(f"[report {time.perf_counter() - args.t0:.0f}s] quality sweep: {scene.name}")
        rs = B.make_rays(scene, cfg["width"], cfg["height"], args.device, inside)
        ray_sets = [r for r in rs if r.name in ("primary", "diffuse")]
        ns = argparse.Namespace(width=cfg["width"], height=cfg["height"], repeats=cfg["repeats"],
                                build_repeats=cfg["build_repeats"], trace_stat=statistics.median)
        refs, oracle = {}, wa.Oracle(scene)
        pts = []
        for kind, params in [("warp_mesh", {})] + sweep_points(values):
            if args.kinds and kind not in args.kinds and kind != "warp_mesh":
                continue
            log(f"  {kind} [{label_of(params)}] ...")
            row = bench_point(scene, kind, params, ray_sets, refs, oracle, ns, args.device)
            rec = {"scene": scene.name, "kind": kind, "label": label_of(params), "params": params}
            if "error" in row:
                rec["error_short"] = cell(row["error"].splitlines()[0])[:100]
            else:
                ry = row["rays"]
                rec.update(build_seconds=row["build_seconds"], memory_mib=row["memory_bytes"] / 2**20,
                           primary_mrays_1t=ry["primary"]["mrays_1t"], primary_ratio_1t=ry["primary"]["ratio_1t"],
                           diffuse_mrays_1t=ry["diffuse"]["mrays_1t"], diffuse_ratio_1t=ry["diffuse"]["ratio_1t"],
                           **summarize_rays(ry))
            pts.append(rec)
        data["sweeps"] += pts
        png = sweep_plot(scene.name, pts, args.out)
        if png:
            data["images"].setdefault("sweeps", []).append(png)
        save(data, args.out)


def sweep_plot(name, pts, out):
    """MRay/s against memory and against build time, one colour per kind."""
    try:  # matplotlib is the report extra; without it the numbers are still in the tables
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("  matplotlib not installed (pip install -e '.[report]'): no sweep plot")
        return None
    ok = [p for p in pts if "error_short" not in p]
    if not ok or not out:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    kinds = list(dict.fromkeys(p["kind"] for p in ok))
    for kind in kinds:
        ps = [p for p in ok if p["kind"] == kind]
        marker = "*" if kind == "warp_mesh" else "o"
        for ax, x in zip(axes, ("memory_mib", "build_seconds")):
            ax.scatter([p[x] for p in ps], [p["primary_mrays_1t"] for p in ps], marker=marker,
                       s=120 if marker == "*" else 36, label=kind)
            for p in ps:
                if p["params"]:
                    ax.annotate(",".join(fmt(v) for v in p["params"].values()), (p[x], p["primary_mrays_1t"]),
                                fontsize=6, xytext=(3, 3), textcoords="offset points")
    for ax, xl in zip(axes, ("memory (MiB)", "build time (s)")):
        ax.set_xscale("log")
        ax.set_xlabel(xl)
        ax.set_ylabel("primary rays, MRay/s (one thread)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"grid quality sweep: {name}")
    fig.tight_layout()
    fn = f"sweep_{B.safe(name)}.png"
    fig.savefig(os.path.join(out, fn), dpi=90)
    plt.close(fig)
    return fn


# ---------------------------------------------------------------- stage 4: dynamic scenes


def run_dynamic_stage(cfg, args, data):
    dc = cfg["dynamic"]
    log(f"[report {time.perf_counter() - args.t0:.0f}s] dynamic scenes")
    kinds = args.kinds or wa.kinds()
    for anim in D.default_animations(dc["frames"], dc["sheet_res"], dc["copies"], dc["mesh"]):
        data["dynamic"].append(D.run_animation(anim, kinds, dc["width"], dc["height"], dc["repeats"], args.device))
        save(data, args.out)


# ---------------------------------------------------------------- JSON and Markdown


def _clean(x):
    """JSON-safe copy: numpy scalars to Python, non-finite floats (strict JSON has none) to None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def save(data, out):
    if out:
        with open(os.path.join(out, "report.json"), "w") as f:
            json.dump(_clean(data), f, indent=1, allow_nan=False)


def device_name(dev):
    if not dev.is_cpu:
        return dev.name
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit():
    c = B.git_commit()
    if c:
        try:
            dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                   text=True, cwd=_HERE).stdout.strip()
            c += "+dirty" if dirty else ""
        except OSError:
            pass
    return c


def markdown_from_json(data):
    """The summary, from the report's JSON alone: every number is a JSON value through fmt()."""
    m = data["meta"]
    th = m["threads_all"]
    L = []
    L.append(f"Device `{m['device']}` ({m['device_name']}), Warp {m['warp']}, commit `{m['commit']}`, "
             f"preset `{m['preset']}`, {fmt(m['resolution'][0])}x{fmt(m['resolution'][1])} primary rays, "
             f"median of {fmt(m['repeats'])} timed traces after a warm-up (build: median of {fmt(m['build_repeats'])}), {fmt(m['elapsed_seconds'])} s in all "
             f"({m['date']}). MRay/s with one thread and with all threads ({fmt(th)}); in brackets the ratio to "
             f"`warp_mesh` on the same rays in the same run. Errors: oracle-confirmed wrong results "
             f"(this row / `warp_mesh`) among the rays where the two disagree; max |Δt| over the rays both hit.")
    modes = ["1"] if th == 1 else ["1", str(th)]

    ok = [r for r in data["rows"] if "error_short" not in r]
    if ok:
        L += ["", "### Which to pick", "",
              "Per scene, the best row for each figure (one thread; ratio to `warp_mesh` in brackets). "
              "Rows with oracle-confirmed errors are not candidates.", "",
              "| scene | fastest primary | fastest shadow | fastest diffuse | fastest build (s) | least memory (MiB) |",
              "|---|---|---|---|---|---|"]
        for sc in data["scenes"]:
            rows = [r for r in ok if r["scene"] == sc["scene"] and not r["ours_wrong"]]
            if not rows:
                continue
            name = lambda r: r["kind"] if r["variant"] == "default" else f"{r['kind']} [{r['variant']}]"  # noqa: E731
            cells = [sc["scene"]]
            for n in ("primary", "shadow", "diffuse"):
                r = max(rows, key=lambda r: r["rays"][n]["mrays_1t"])
                cells.append(f"{name(r)}: {fmt(r['rays'][n]['mrays_1t'])} ({fmt(r['rays'][n]['ratio_1t'])}x)")
            r = min(rows, key=lambda r: r["build_seconds"])
            cells.append(f"{name(r)}: {fmt(r['build_seconds'])}")
            r = min(rows, key=lambda r: r["memory_mib"])
            cells.append(f"{name(r)}: {fmt(r['memory_mib'])}")
            L.append("| " + " | ".join(cells) + " |")

    L += ["", "### Every structure on every scene", ""]
    for sc in data["scenes"]:
        rows = [r for r in data["rows"] if r["scene"] == sc["scene"]]
        L.append(f"**{sc['scene']}** ({fmt(sc['triangles'])} triangles)" +
                 (f" — [picture and heatmaps]({sc['png']})" if sc.get("png") else ""))
        L.append("")
        hdr = ["kind", "variant", "build s", "memory MiB"]
        for t in modes:
            for n in ("primary", "shadow", "diffuse"):
                hdr.append(f"{n} {'one thread' if t == '1' else 'all threads'}")
        hdr += ["disagree", "errors ours/ref", "max abs Δt"]
        L.append("| " + " | ".join(hdr) + " |")
        L.append("|" + "---|" * len(hdr))
        for r in rows:
            if "error_short" in r:
                L.append(f"| {r['kind']} | {r['variant']} | build failed: {r['error_short']} |")
                continue
            cells = [r["kind"], r["variant"], fmt(r["build_seconds"]), fmt(r["memory_mib"])]
            for t in modes:
                for n in ("primary", "shadow", "diffuse"):
                    e = r["rays"].get(n)
                    cells.append(f"{fmt(e[f'mrays_{t}t'])} ({fmt(e[f'ratio_{t}t'])}x)" if e else "-")
            if r["disagreements"] is None:
                cells += ["reference", "-", "-"]
            else:
                cells += [fmt(r["disagreements"]), f"{fmt(r['ours_wrong'])}/{fmt(r['ref_wrong'])}",
                          fmt(r["max_abs_dt"])]
            L.append("| " + " | ".join(cells) + " |")
        L.append("")
    if data["images"].get("heatmaps"):
        L += ["Per-pixel cost (cells or nodes visited + triangles tested) of every structure on the same view, "
              "one scene per row, the same scale within a row (`warp_mesh` counts no cost and is left out):", "", f"![cost heatmaps]({data['images']['heatmaps']})", ""]

    passes = [r for r in data["rows"] if r.get("pass_seconds")]
    if passes:
        L += ["### Build time by pass (seconds)", "", "| scene | kind | variant | build s | passes |", "|---|---|---|---|---|"]
        for r in passes:
            ps = "; ".join(f"{k} {fmt(v)}" for k, v in r["pass_seconds"].items())
            L.append(f"| {r['scene']} | {r['kind']} | {r['variant']} | {fmt(r['build_seconds'])} | {ps} |")
        L.append("")

    if data["tradeoffs"]:
        L += ["### Speed against error", "",
              "One thread, ratio to `warp_mesh` in brackets. Leaks: rays from inside a closed mesh, aimed at its "
              "vertices (half of them) and at points of its edges, that escape (miss everything). The oracle "
              "counts a ray through an edge or a vertex as a tie, not an error, so a leak shows as a "
              "disagreement and in the leak columns.", ""]
        for name in dict.fromkeys(t["scene"] for t in data["tradeoffs"]):
            L += [f"**{name}**", "",
                  "| group | kind | setting | build s | memory MiB | primary MRay/s | diffuse MRay/s | disagree | "
                  "errors ours/ref | max abs Δt | leaks / rays | leak rate |",
                  "|" + "---|" * 12]
            for t in (t for t in data["tradeoffs"] if t["scene"] == name):
                if "error_short" in t:
                    L.append(f"| {t['group']} | {t['kind']} | {t['label']} | build failed: {t['error_short']} |")
                    continue
                err = ("reference", "-", "-") if t["disagreements"] is None else (
                    fmt(t["disagreements"]), f"{fmt(t['ours_wrong'])}/{fmt(t['ref_wrong'])}", fmt(t["max_abs_dt"]))
                leak = "-" if t["leak_rays"] is None else f"{fmt(t['leak_rays'])} / {fmt(t['inside_rays'])}"
                L.append(f"| {t['group']} | {t['kind']} | {t['label']} | {fmt(t['build_seconds'])} | "
                         f"{fmt(t['memory_mib'])} | {fmt(t['primary_mrays_1t'])} ({fmt(t['primary_ratio_1t'])}x) | "
                         f"{fmt(t['diffuse_mrays_1t'])} ({fmt(t['diffuse_ratio_1t'])}x) | {err[0]} | {err[1]} | "
                         f"{err[2]} | {leak} | {fmt(t['leak_rate'])} |")
            L.append("")

    if data["sweeps"]:
        L += ["### Grid quality sweeps", "", "One thread; ratio to `warp_mesh` in brackets.", ""]
        for name in dict.fromkeys(p["scene"] for p in data["sweeps"]):
            L += [f"**{name}**", "", "| kind | parameters | build s | memory MiB | primary MRay/s | diffuse MRay/s | errors |",
                  "|---|---|---|---|---|---|---|"]
            for p in (p for p in data["sweeps"] if p["scene"] == name):
                if "error_short" in p:
                    L.append(f"| {p['kind']} | {p['label']} | build failed: {p['error_short']} |")
                    continue
                L.append(f"| {p['kind']} | {p['label']} | {fmt(p['build_seconds'])} | {fmt(p['memory_mib'])} | "
                         f"{fmt(p['primary_mrays_1t'])} ({fmt(p['primary_ratio_1t'])}x) | "
                         f"{fmt(p['diffuse_mrays_1t'])} ({fmt(p['diffuse_ratio_1t'])}x) | "
                         f"{'reference' if p['ours_wrong'] is None else fmt(p['ours_wrong'])} |")
            L.append("")
        for png in data["images"].get("sweeps", []):
            L += [f"![grid quality sweep]({png})", ""]

    if data["dynamic"]:
        L += ["### Dynamic scenes", "",
              "Per frame: rebuild every structure (or refit one `wp.Mesh` after overwriting its points) and "
              "trace the primary rays with all threads; medians over the timed frames. Break-even: the rays "
              "per frame above which the structure's faster tracing pays for its build against the refitted "
              "`wp.Mesh` (below: it is cheaper up to that count). Errors: oracle-confirmed, summed over all "
              "frames, against the rebuilt `wp.Mesh`.", ""]
        for a in data["dynamic"]:
            L += [f"**{a['animation']}** ({fmt(a['triangles'])} triangles, {fmt(a['timed_frames'])} timed frames, "
                  f"{fmt(a['rays_per_frame'])} rays per frame, {fmt(a['threads'])} threads, a frame's trace the median of "
                  f"{fmt(a['trace_repeats'])})", "",
                  "| kind | per frame | build ms | trace ms | frames/s | ns per ray | break-even rays vs refit | "
                  "errors | disagree | max abs Δt |", "|" + "---|" * 10]
            for r in a["rows"]:
                if "error" in r:
                    L.append(f"| {r['kind']} | {r['mode']} | failed: {r['error_short']} |")
                    continue
                be = r["break_even"] if r["break_even_rays"] is None else f"{r['break_even']} {fmt(r['break_even_rays'])}"
                L.append(f"| {r['kind']} | {r['mode']} | {fmt(r['build_ms'])} | {fmt(r['trace_ms'])} | "
                         f"{fmt(r['fps'])} | {fmt(r['ns_per_ray'])} | {be} | {fmt(r['ours_wrong'])} | "
                         f"{fmt(r['disagreements'])} | {fmt(r['max_abs_dt'])} |")
            L.append("")
    return "\n".join(L).rstrip() + "\n"


# ---------------------------------------------------------------- main


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--quick", dest="preset", action="store_const", const="quick", help="CI-sized (~3 min)")
    g.add_argument("--tiny", dest="preset", action="store_const", const="tiny", help="seconds, for the test")
    g.add_argument("--preset", choices=sorted(PRESETS), help="full (default), quick or tiny")
    ap.add_argument("--device", default="cpu", help="cpu or cuda:0 (same code path)")
    ap.add_argument("--out", default="out/report")
    ap.add_argument("--kinds", nargs="*", help="restrict to these kinds (warp_mesh is always run)")
    ap.add_argument("--scenes", nargs="*", help="restrict the main table to these scene names (file stems or "
                                                "procedural names of the preset)")
    ap.add_argument("--skip", nargs="*", default=[], choices=["main", "tradeoffs", "sweeps", "dynamic"],
                    help="stages to leave out")
    ap.add_argument("--width", type=int)
    ap.add_argument("--height", type=int)
    ap.add_argument("--repeats", type=int)
    args = ap.parse_args(argv)
    args.preset = args.preset or "full"
    cfg = copy.deepcopy(PRESETS[args.preset])
    for k in ("width", "height", "repeats"):
        if getattr(args, k):
            cfg[k] = getattr(args, k)
    args.t0 = time.perf_counter()
    os.makedirs(args.out, exist_ok=True)
    dev = wp.get_device(args.device)
    threads_all, _ = B.thread_modes(args.device)
    data = {
        "meta": {"schema": SCHEMA_VERSION, "preset": args.preset, "device": str(dev), "device_name": device_name(dev),
                 "warp": wp.config.version, "commit": commit(), "python": platform.python_version(),
                 "date": time.strftime("%Y-%m-%d %H:%M"), "resolution": [cfg["width"], cfg["height"]],
                 "repeats": cfg["repeats"], "build_repeats": cfg["build_repeats"], "threads_all": threads_all,
                 "cpu_cores": default_threads(), "kinds": list(args.kinds or wa.kinds()), "elapsed_seconds": None},
        "scenes": [], "rows": [], "tradeoffs": [], "sweeps": [], "dynamic": [], "images": {},
    }
    log(f"report preset {args.preset} on {dev} ({data['meta']['device_name']}), kinds {', '.join(data['meta']['kinds'])}")
    if "main" not in args.skip:
        run_main(cfg, args, data, args.out, args.scenes)
    if "tradeoffs" not in args.skip:
        run_tradeoffs(cfg, args, data)
    if "sweeps" not in args.skip:
        run_sweeps(cfg, args, data)
    if "dynamic" not in args.skip:
        run_dynamic_stage(cfg, args, data)
    data["meta"]["elapsed_seconds"] = time.perf_counter() - args.t0
    save(data, args.out)
    with open(os.path.join(args.out, "report.json")) as f:  # the summary sees only what the JSON holds
        md = markdown_from_json(json.load(f))
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write(md)
    log(f"report done in {data['meta']['elapsed_seconds']:.0f} s: {args.out}/report.json, summary.md, PNGs")
    return data


if __name__ == "__main__":
    main()
