"""Dynamic scenes: per frame, rebuild + trace for every kind against wp.Mesh rebuild and wp.Mesh refit.

    python bench/dynamic.py [--frames 4 --width 64 --height 48 --out out/dynamic]

Two animations with fixed triangle connectivity:
  * ``ripple``: a procedural rippling sheet (a height field whose wave moves every frame);
  * ``copies``: rigid copies of a shared-scene mesh (utah_teapot by default) orbiting and spinning.
Every frame the vertices change; each kind is rebuilt from scratch, ``refit`` keeps one wp.Mesh and
calls ``mesh.refit()`` after overwriting its points in place. Primary rays from a camera fixed over
the whole animation are traced with all threads; the results of every kind are compared with the
rebuilt wp.Mesh by ``wa.compare`` (oracle-confirmed errors). Frame 0 is a warm-up and not timed.

Uploading the new vertices is excluded from every timing (it is the same for all). The break-even
ray count N* solves build_x + N * ray_x = refit + N * ray_refit: a kind that builds slower but
traces faster than the refitted wp.Mesh pays for its build above N* rays per frame."""

import argparse
import json
import os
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
from warp_accel.parallel import default_threads  # noqa: E402
from benchmark import BRUTE_FORCE_MAX_TRIS, RaySet, log, time_trace  # noqa: E402


# ---------------------------------------------------------------- animations


class Animation:
    """Fixed faces, vertices(frame) -> (V, 3) float32, and a bounding box over all frames."""

    def __init__(self, name, faces, vertices_fn, frames, source=None):
        self.name, self.faces, self.vertices, self.frames, self.source = name, faces, vertices_fn, frames, source
        vs = [vertices_fn(f) for f in range(frames)]
        self.lo = np.min([v.min(axis=0) for v in vs], axis=0)
        self.hi = np.max([v.max(axis=0) for v in vs], axis=0)

    def scene(self, frame):
        return wa.Scene(self.vertices(frame), self.faces, name=f"{self.name}[{frame}]")

    def camera(self, width, height, device):
        """Primary rays of a camera that sees the whole animation (from its overall box)."""
        from warp_accel.scenes.procedural import box_mesh

        v, f = box_mesh(self.lo, self.hi)
        box = wa.Scene(v, f, name="box")
        eye, target, up = R.default_view(box, aspect=width / height)
        return R.camera_rays(box, width, height, eye=eye, target=target, up=up, device=device)


def ripple(res=64, frames=4, amplitude=0.08, waves=3.0):
    """A res x res sheet over [-1, 1]^2 (2 res^2 triangles), height sin(k r - phase)."""
    s = np.linspace(-1.0, 1.0, res + 1)
    gx, gz = np.meshgrid(s, s, indexing="ij")
    i, k = np.meshgrid(np.arange(res), np.arange(res), indexing="ij")
    i, k = i.reshape(-1), k.reshape(-1)
    p = lambda a, b: a * (res + 1) + b  # noqa: E731
    faces = np.concatenate([np.stack([p(i, k), p(i + 1, k), p(i + 1, k + 1)], 1),
                            np.stack([p(i, k), p(i + 1, k + 1), p(i, k + 1)], 1)]).astype(np.int32)
    r = np.hypot(gx, gz).reshape(-1)

    def vertices(frame):
        phase = 2.0 * np.pi * frame / max(frames, 1)
        y = amplitude * np.sin(waves * np.pi * r - phase) * np.exp(-r)
        return np.stack([gx.reshape(-1), y, gz.reshape(-1)], 1).astype(np.float32)

    return Animation(f"ripple sheet {res}x{res}", faces, vertices, frames, source="procedural")


def rigid_copies(base, copies=4, frames=4):
    """``copies`` rigid copies of ``base`` (a Scene) on a circle, orbiting and spinning about y."""
    v0 = base.vertices.astype(np.float64)
    lo, hi = base.bounds
    v0 = v0 - 0.5 * (lo + hi)
    size = float(np.max(hi - lo))
    radius = size * max(1.0, copies / np.pi)  # neighbours about one size apart: they never overlap
    nv = len(v0)
    faces = np.concatenate([base.faces + c * nv for c in range(copies)]).astype(np.int32)

    def vertices(frame):
        out = []
        for c in range(copies):
            orbit = 2.0 * np.pi * (c / copies + 0.25 * frame / max(frames, 1))
            spin = 2.0 * np.pi * frame / max(frames, 1) + c
            cs, sn = np.cos(spin), np.sin(spin)
            rot = np.array([[cs, 0.0, sn], [0.0, 1.0, 0.0], [-sn, 0.0, cs]])
            bob = 0.2 * size * np.sin(spin)
            out.append(v0 @ rot.T + [radius * np.cos(orbit), bob, radius * np.sin(orbit)])
        return np.concatenate(out).astype(np.float32)

    return Animation(f"{copies} x {base.name}", faces, vertices, frames, source=base.name)


def default_animations(frames, sheet_res, copies, mesh="utah_teapot.ply"):
    """The procedural ripple and rigid copies of a shared mesh (procedural teapot-like object when the
    shared scenes are not there)."""
    anims = [ripple(sheet_res, frames)]
    path = os.path.join(wa.scenes_dir(), mesh)
    if os.path.exists(path):
        base = wa.load_scene(path)
    else:
        from warp_accel.scenes.procedural import teapot_like

        v, f = teapot_like(3)
        base = wa.Scene(v.astype(np.float32), f.astype(np.int32), name="teapot_like (procedural)")
    anims.append(rigid_copies(base, copies, frames))
    return anims


# ---------------------------------------------------------------- measurement


def break_even(build_s, ray_s, ref_build_s, ref_ray_s):
    """(rays, sense): the rays per frame where build + N ray = ref_build + N ref_ray, and whether the
    structure wins "above" or "below" that count, or "always" / "never"."""
    db = build_s - ref_build_s
    dr = ref_ray_s - ray_s  # per-ray saving
    if db <= 0 and dr >= 0:
        return None, "always"
    if db > 0 and dr <= 0:
        return None, "never"
    n = db / dr
    return float(n), ("above" if db > 0 else "below")


def _prepare(scene, device):
    # uploads outside every timing (Scene caches them per device)
    scene.tri_verts_array(device)
    scene.points_array(device)
    scene.indices_array(device)


def run_animation(anim, kinds, width, height, repeats, device="cpu", threads=None):
    """Per-kind medians over the timed frames; see the module docstring."""
    dev = wp.get_device(device)
    threads = threads or (default_threads() if dev.is_cpu else 1)
    n_tris = len(anim.faces)
    kinds = [k for k in kinds if k != "brute_force" or n_tris <= BRUTE_FORCE_MAX_TRIS]
    if "warp_mesh" not in kinds:
        kinds = ["warp_mesh"] + kinds
    o, d = anim.camera(width, height, device)
    rs = RaySet("primary", o, d, None, False, device)
    log(f"== dynamic {anim.name}: {n_tris} triangles, {anim.frames} frames (first is warm-up), {rs.n} rays")
    # our structures that refit: forced refit every frame (the quality loss), and update's "auto" rule
    refits = {}
    for k in kinds:
        if k != "warp_mesh" and wa.accel._REGISTRY[k].can_refit():
            refits[f"{k}_refit"] = (k, "refit")
            refits[f"{k}_auto"] = (k, "auto")
    live = {}
    per = {k: {"build": [], "trace": [], "ours_wrong": 0, "disagree": 0, "max_abs_dt": 0.0, "error": None}
           for k in kinds + list(refits) + ["warp_mesh_refit"]}
    refit_scene = anim.scene(0)
    refit_scene.name = f"{anim.name}[refit]"
    _prepare(refit_scene, device)
    refit = wa.build(refit_scene, "warp_mesh", device=device)
    pts = refit.mesh.points
    for frame in range(anim.frames):
        scene = anim.scene(frame)
        _prepare(scene, device)
        oracle = wa.Oracle(scene)
        ref_hits = None
        for kind in kinds:
            rec = per[kind]
            if rec["error"]:
                continue
            try:
                accel = wa.build(scene, kind, device=device)
            except Exception as e:  # reported, not hidden
                rec["error"] = repr(e)
                log(f"  {kind}: build failed: {e!r}")
                continue
            sec = time_trace(accel, rs, threads, repeats, statistics.median)
            hits = rs.hits()
            if kind == "warp_mesh":
                ref_hits = hits
            else:
                _record_compare(rec, hits, ref_hits, scene, rs, oracle)
            if frame > 0:
                rec["build"].append(accel.stats["build_seconds"])
                rec["trace"].append(sec)
            del accel
        # our refits: one structure built at frame 0, updated every frame (update's own timer: the
        # triangles reordered into leaf order and the boxes redone; the upload was made by _prepare)
        for name, (kind, mode) in refits.items():
            rec = per[name]
            if rec["error"]:
                continue
            try:
                if frame == 0:
                    live[name] = wa.build(scene, kind, device=device)
                    rec["updates"] = []
                else:
                    rec["updates"].append(live[name].update(scene, mode=mode))
            except Exception as e:  # reported, not hidden
                rec["error"] = repr(e)
                log(f"  {name}: failed: {e!r}")
                continue
            sec = time_trace(live[name], rs, threads, repeats, statistics.median)
            _record_compare(rec, rs.hits(), ref_hits, scene, rs, oracle)
            if frame > 0:
                rec["build"].append(live[name].stats["update_seconds"])
                rec["trace"].append(sec)
                rec["sah_growth"] = live[name].stats.get("refit_sah_growth")
                rec["last_trace_vs_rebuild"] = sec / per[kind]["trace"][-1] if per[kind]["trace"] else None
        # refit: overwrite the points in place, then refit the BVH
        rec = per["warp_mesh_refit"]
        pts.assign(scene.vertices)
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        refit.mesh.refit()
        wp.synchronize_device(dev)
        refit_s = time.perf_counter() - t0
        sec = time_trace(refit, rs, threads, repeats, statistics.median)
        _record_compare(rec, rs.hits(), ref_hits, scene, rs, oracle)
        if frame > 0:
            rec["build"].append(refit_s)
            rec["trace"].append(sec)
        log(f"  frame {frame}: done")
    rows = []
    ref = per["warp_mesh_refit"]
    ref_b = statistics.median(ref["build"]) if ref["build"] else float("nan")
    ref_r = statistics.median(ref["trace"]) / rs.n if ref["trace"] else float("nan")
    for name in kinds + list(refits) + ["warp_mesh_refit"]:
        rec = per[name]
        kind, mode = refits.get(name, ("warp_mesh", "refit") if name == "warp_mesh_refit" else (name, "rebuild"))
        row = {"kind": kind, "mode": mode}
        if name in refits:
            row.update(updates=rec.get("updates"), sah_growth_last=rec.get("sah_growth"),
                       trace_vs_rebuild_last=rec.get("last_trace_vs_rebuild"))
        if rec["error"] or not rec["build"]:
            row["error"] = rec["error"] or "no timed frame"
            row["error_short"] = row["error"].splitlines()[0][:100].replace("|", "/")
            rows.append(row)
            continue
        b = statistics.median(rec["build"])
        t = statistics.median(rec["trace"])
        n_star, sense = break_even(b, t / rs.n, ref_b, ref_r)
        row.update(build_seconds=b, trace_seconds=t, build_ms=1e3 * b, trace_ms=1e3 * t, fps=1.0 / (b + t),
                   ns_per_ray=1e9 * t / rs.n, mrays=rs.n / t / 1e6,
                   break_even_rays=n_star, break_even=sense,
                   ours_wrong=rec["ours_wrong"], disagreements=rec["disagree"], max_abs_dt=rec["max_abs_dt"])
        rows.append(row)
        log(f"  {row['kind']} [{row['mode']}]: build {b * 1e3:.2f} ms, trace {t * 1e3:.2f} ms, "
            f"{row['fps']:.1f} fps, break-even vs refit {sense} {n_star if n_star is None else round(n_star)}, "
            f"errors {rec['ours_wrong']}")
    return {"animation": anim.name, "source": anim.source, "triangles": n_tris, "frames": anim.frames,
            "timed_frames": anim.frames - 1, "rays_per_frame": rs.n, "threads": threads, "trace_repeats": repeats,
            "rows": rows}


def _record_compare(rec, hits, ref_hits, scene, rs, oracle):
    if ref_hits is None:  # the rebuilt wp.Mesh failed: nothing to compare with
        return
    c = wa.compare(hits, ref_hits, scene, rs.o_np, rs.d_np, 0.0, rs.tmax_np, any_hit=rs.any_hit, oracle=oracle)
    rec["ours_wrong"] += c.ours_wrong
    rec["disagree"] += c.hit_miss + c.t_diff
    rec["max_abs_dt"] = max(rec["max_abs_dt"], c.max_abs_dt)


def run_dynamic(kinds=None, frames=4, sheet_res=64, copies=4, width=64, height=48, repeats=2, device="cpu",
                mesh="utah_teapot.ply"):
    kinds = list(kinds or wa.kinds())
    return [run_animation(a, kinds, width, height, repeats, device)
            for a in default_animations(frames, sheet_res, copies, mesh)]


def markdown(res, command=None):
    """The dynamic-scene tables from the JSON alone."""
    meta = res.get("meta", {}) if isinstance(res, dict) else {}
    anims = res["animations"] if isinstance(res, dict) else res
    L = []
    if command or meta.get("command"):
        L += ["```", command or meta["command"], "```", ""]
    if meta:
        L += [f"Device `{meta['device']}`, Warp {meta['warp']}, commit {meta['commit']}, {meta['date']}; "
              f"per frame: the update (rebuild, or refit / update(mode='auto') of one structure built at frame 0; "
              f"the vertex upload excluded) and a trace of the same primary rays with all threads; medians over "
              f"the timed frames (frame 0 is a warm-up). Break-even: rays per frame above which a row beats "
              f"`wp.Mesh.refit()` + its trace (build + N ray = refit + N ray_refit).", ""]
    hdr = ["animation", "kind", "mode", "update ms", "trace ms", "MRay/s", "break-even vs wp.Mesh refit",
           "last refit: SAH growth, trace ×rebuild", "errors"]
    L += ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    for a in anims:
        first = True
        for r in a["rows"]:
            name = f"{a['animation']} ({a['triangles']:,} tris, {a['rays_per_frame']:,} rays)" if first else ""
            first = False
            if "error" in r:
                L.append(f"| {name} | {r['kind']} | {r['mode']} | failed: {r['error_short']} | | | | | |")
                continue
            be = r["break_even"] if r["break_even_rays"] is None else f"{r['break_even']} {r['break_even_rays']:,.0f}"
            q = "-"
            if r.get("sah_growth_last") is not None:
                tv = r.get("trace_vs_rebuild_last")
                q = f"{r['sah_growth_last']:.2f}, {tv:.2f}x" if tv is not None else f"{r['sah_growth_last']:.2f}"
                if r.get("updates"):
                    q += f" ({sum(u != 'refit' for u in r['updates'])} rebuilt)"
            L.append(f"| {name} | {r['kind']} | {r['mode']} | {r['build_ms']:.2f} | {r['trace_ms']:.2f} | "
                     f"{r['mrays']:.2f} | {be} | {q} | {r['ours_wrong']} |")
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--sheet-res", type=int, default=64)
    ap.add_argument("--copies", type=int, default=4)
    ap.add_argument("--mesh", default="utah_teapot.ply")
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--kinds", nargs="*")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="out/dynamic")
    a = ap.parse_args(argv)
    if a.frames < 2:
        raise SystemExit("--frames must be >= 2 (frame 0 is a warm-up)")
    anims = run_dynamic(a.kinds, a.frames, a.sheet_res, a.copies, a.width, a.height, a.repeats, a.device, a.mesh)
    from benchmark import git_commit

    meta = {"command": "python bench/dynamic.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "device": a.device, "warp": wp.config.version, "commit": git_commit(),
            "date": time.strftime("%Y-%m-%d %H:%M")}
    res = {"meta": meta, "animations": anims}
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "dynamic.json"), "w") as f:
        json.dump(res, f, indent=1)
    with open(os.path.join(a.out, "dynamic.md"), "w") as f:
        f.write(markdown(res))
    print(markdown(res))
    log(f"wrote {a.out}/dynamic.json and dynamic.md")


if __name__ == "__main__":
    main()
