"""Benchmark of the BVH point and counting queries (warp_accel.queries) against wp.Mesh.

    python bench/queries.py                              # stanford_bunny, utah_teapot, dabrovic_sponza, igea
    python bench/queries.py --scenes igea cycloidal --points 50000 --repeats 7 --out out/queries.json

Per scene (shared meshes by name from $WARP_ACCEL_SCENES, or paths):
- closest point on two point sets: "near" (area-weighted surface samples moved by up to 2 % of the box
  diagonal in a random direction) and "box" (uniform in the box grown by 10 %); ours (the default
  4-wide build) against wp.mesh_query_point_no_sign (max_dist 1e30) in a Warp kernel on the same points;
- count_hits (rays from uniform points of the box, uniform directions, t >= 0) against
  wp.mesh_query_ray_count_intersections;
- closed meshes only: contains against the parity of one wp.mesh_query_ray_count_intersections ray (the
  same work as one clean cast) and against wp.mesh_query_point_sign_winding_number (closest point + sign,
  support_winding_number=True), and signed_distance against the latter.
Timing: kernels on device arrays (numpy conversion and validation excluded for both sides), after one
warm-up launch (compile excluded); the median of --repeats; one host thread, and all threads (ours via
parallel.run_interleaved; wp.Mesh launched the same way over interleaved blocks). Errors: on a subset of
--subset items, against brute force: the float64 point-triangle distance over every triangle (kernel),
the build's own triangle test over every triangle (count), a float64 generalized winding number (inside;
judged where the brute-force distance exceeds 2^-16 of the coordinates' magnitude). The brute-force
closest point uses our float64 point-triangle distance, so our error 0 there means the traversal found
the brute-force minimum (tests/test_queries.py judges the distance itself by an independent numpy
oracle); wp.Mesh's error is its float32 rounding. ×brute: our queries per second (whole set) over brute
force's on the subset, one thread, one timed run after a warm-up. Prints a markdown table; --out writes
every number as JSON."""

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING

import warp_accel as wa  # noqa: E402
from warp_accel import parallel  # noqa: E402
from warp_accel import queries as Q  # noqa: E402
from warp_accel.kernels import queries as QK  # noqa: E402
from warp_accel.kernels.geometry import Triangles, direction_scale, intersect_triangle, make_ray  # noqa: E402

DEFAULT_SCENES = ["stanford_bunny", "utah_teapot", "dabrovic_sponza", "igea"]
BLOCK = int(QK.BLOCK)


# ---------------------------------------------------------------- wp.Mesh and brute-force kernels

@wp.func
def _block_index(tid: int, first: int, stride: int) -> int:
    return ((tid // 64) * stride + first) * 64 + tid % 64


@wp.kernel
def warp_closest_kernel(mesh: wp.uint64, p: wp.array(dtype=wp.vec3), first: int, stride: int,
                        dist: wp.array(dtype=float), face: wp.array(dtype=int)):
    i = _block_index(wp.tid(), first, stride)
    if i >= p.shape[0]:
        return
    q = wp.mesh_query_point_no_sign(mesh, p[i], 1.0e30)
    if q.result:
        dist[i] = wp.length(p[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
        face[i] = q.face
    else:
        dist[i] = wp.inf
        face[i] = -1


@wp.kernel
def warp_count_kernel(mesh: wp.uint64, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3), first: int,
                      stride: int, out: wp.array(dtype=int)):
    i = _block_index(wp.tid(), first, stride)
    if i >= o.shape[0]:
        return
    out[i] = wp.mesh_query_ray_count_intersections(mesh, o[i], d[i], -1)


@wp.kernel
def warp_parity_kernel(mesh: wp.uint64, p: wp.array(dtype=wp.vec3), first: int, stride: int,
                       out: wp.array(dtype=int)):
    """One ray's parity: what a user writes for inside/outside with Warp's counting query."""
    i = _block_index(wp.tid(), first, stride)
    if i >= p.shape[0]:
        return
    c = wp.mesh_query_ray_count_intersections(mesh, p[i], wp.vec3(0.601172, -0.772988, 0.202685), -1)
    out[i] = c % 2


@wp.kernel
def warp_winding_kernel(mesh: wp.uint64, p: wp.array(dtype=wp.vec3), first: int, stride: int,
                        sd: wp.array(dtype=float), inside: wp.array(dtype=int)):
    i = _block_index(wp.tid(), first, stride)
    if i >= p.shape[0]:
        return
    q = wp.mesh_query_point_sign_winding_number(mesh, p[i], 1.0e30, 2.0, 0.5)
    if q.result:
        d = wp.length(p[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
        sd[i] = d * q.sign
        inside[i] = wp.where(q.sign < 0.0, 1, 0)
    else:
        sd[i] = wp.inf
        inside[i] = 0


@wp.kernel
def brute_count_kernel(tris: Triangles, n: int, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3),
                       out: wp.array(dtype=int)):
    i = wp.tid()
    s = direction_scale(d[i])
    ray = make_ray(o[i], d[i] * s)
    c = int(0)
    for j in range(n):
        if intersect_triangle(tris, ray, j, 0.0, wp.inf)[0] < wp.inf:
            c += 1
    out[i] = c


@wp.kernel
def brute_winding_kernel(verts: wp.array(dtype=wp.vec3), n: int, p: wp.array(dtype=wp.vec3),
                         out: wp.array(dtype=wp.float64)):
    """Generalized winding number in float64 (solid angles, van Oosterom-Strackee)."""
    i = wp.tid()
    q = wp.vec3d(p[i])
    w = wp.float64(0.0)
    for j in range(n):
        a = wp.vec3d(verts[3 * j]) - q
        b = wp.vec3d(verts[3 * j + 1]) - q
        c = wp.vec3d(verts[3 * j + 2]) - q
        la = wp.length(a)
        lb = wp.length(b)
        lc = wp.length(c)
        num = wp.dot(a, wp.cross(b, c))
        den = la * lb * lc + wp.dot(a, b) * lc + wp.dot(b, c) * la + wp.dot(c, a) * lb
        w += wp.float64(2.0) * wp.atan2(num, den)
    out[i] = w / wp.float64(4.0 * 3.141592653589793)


# ---------------------------------------------------------------- inputs


def resolve_scene(name):
    if os.path.exists(name):
        return wa.load_scene(name)
    path = os.path.join(wa.scenes_dir(), name if name.endswith(".ply") else name + ".ply")
    if not os.path.exists(path):
        raise SystemExit(f"scene {name!r} not found (looked for {path})")
    return wa.load_scene(path)


def point_sets(scene, n, seed):
    rng = np.random.default_rng(seed)
    v = scene.vertices.astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    diag = float(np.linalg.norm(hi - lo))
    tv = v[scene.faces]
    area = 0.5 * np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1)
    k = rng.choice(len(tv), n, p=area / area.sum())
    b = rng.dirichlet(np.ones(3), n)
    on = np.einsum("ij,ijk->ik", b, tv[k])
    dirn = rng.normal(size=(n, 3))
    dirn /= np.linalg.norm(dirn, axis=1, keepdims=True)
    near = on + dirn * rng.uniform(0.0, 0.02 * diag, (n, 1))
    c, ext = 0.5 * (lo + hi), (hi - lo) * 1.1
    box = c + (rng.random((n, 3)) - 0.5) * ext
    o = c + (rng.random((n, 3)) - 0.5) * (hi - lo)
    d = rng.normal(size=(n, 3))
    return {"near": near.astype(np.float32), "box": box.astype(np.float32)}, o.astype(np.float32), \
        d.astype(np.float32), diag


# ---------------------------------------------------------------- timing


def timed(fn, repeats):
    fn()  # warm-up (compile, first touch)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def timed_once(fn, dev):
    """Brute force: a warm-up call (its results are the error reference), then one timed call."""
    fn()
    wp.synchronize_device(dev)
    t = time.perf_counter()
    fn()
    wp.synchronize_device(dev)
    return time.perf_counter() - t


def interleaved(kernel, n, before, after, threads, dev):
    nb = (n + BLOCK - 1) // BLOCK

    def launch(first, stride, count):
        wp.launch(kernel, count * BLOCK, before + [first, stride] + after, device=dev)

    def run():
        parallel.run_interleaved(launch, nb, threads)
        wp.synchronize_device(dev)

    return run


def speed(ours, theirs, n, repeats, modes):
    """{'1T': {...}, 'allT': {...}}: queries per second of both and the ratio."""
    out = {}
    for label, th in modes:
        a = timed(ours(th), repeats)
        b = timed(theirs(th), repeats)
        out[label] = {"ours_qps": n / a, "ref_qps": n / b, "ratio": b / a}
    return out


# ---------------------------------------------------------------- one scene


def bench_scene(scene, args, dev):
    accel = wa.build(scene, "bvh", device=dev)
    h = accel.handle
    tree = 0 if accel.keeps_wide() else 1
    mesh = wp.Mesh(points=wp.array(scene.vertices, dtype=wp.vec3, device=dev),
                   indices=wp.array(scene.faces.reshape(-1), dtype=int, device=dev), support_winding_number=True)
    sets, ro, rd, diag = point_sets(scene, args.points, args.seed)
    n = args.points
    modes = [("1T", 1), ("allT", None)]
    closed = Q.mesh_closed_info(accel)["closed"]
    res = {"scene": scene.name, "triangles": scene.num_triangles, "closed": closed, "diag": diag, "queries": {}}
    wp.load_module(QK, device=dev)
    m = args.subset
    verts = scene.tri_verts_array(dev)
    q = res["queries"]

    # closest point
    for set_name, P in sets.items():
        p = wp.array(P, dtype=wp.vec3, device=dev)
        out = {k: wp.empty(n, dtype=t, device=dev) for k, t in
               (("dist", float), ("prim", int), ("u", float), ("v", float), ("point", wp.vec3), ("inside", int),
                ("visits", int), ("tests", int))}
        wd, wf = wp.empty(n, dtype=float, device=dev), wp.empty(n, dtype=int, device=dev)
        ours = lambda th: interleaved(QK.closest_point_kernel, n, [h, p, float("inf"), tree, 0],  # noqa: E731
                                      [out[k] for k in ("dist", "prim", "u", "v", "point", "inside", "visits",
                                                        "tests")], th, dev)
        theirs = lambda th: interleaved(warp_closest_kernel, n, [mesh.id, p], [wd, wf], th, dev)  # noqa: E731
        sp = speed(ours, theirs, n, args.repeats, modes)
        bd, bp = wp.empty(m, dtype=float, device=dev), wp.empty(m, dtype=int, device=dev)
        brute_s = timed_once(lambda: wp.launch(QK.brute_closest_point_kernel, m, [h.tris, h.prim_idx,  # noqa: E731
                                                                                   scene.num_triangles, p[:m], bd,
                                                                                   bp], device=dev), dev)
        sp["1T"]["brute_qps"] = m / brute_s
        bd = bd.numpy().astype(np.float64)
        ours_err = np.abs(out["dist"].numpy()[:m] - bd).max()
        warp_err = np.abs(wd.numpy()[:m] - bd).max()
        q[f"closest_point/{set_name}"] = dict(sp, err_ours=float(ours_err), err_ref=float(warp_err),
                                              err_unit="abs distance",
                                              tests_per_query=float(out["tests"].numpy().mean()),
                                              visits_per_query=float(out["visits"].numpy().mean()),
                                              agree_ref=float(np.mean(np.abs(out["dist"].numpy() - wd.numpy()) <=
                                                                      1e-6 * diag)))

    # count_hits
    o = wp.array(ro, dtype=wp.vec3, device=dev)
    d = wp.array(rd, dtype=wp.vec3, device=dev)
    t0 = wp.zeros(n, dtype=float, device=dev)
    t1 = wp.full(n, float("inf"), dtype=float, device=dev)
    cnt, wcnt = wp.empty(n, dtype=int, device=dev), wp.empty(n, dtype=int, device=dev)
    ours = lambda th: interleaved(QK.count_hits_kernel, n, [h, o, d, t0, t1, tree], [cnt], th, dev)  # noqa: E731
    theirs = lambda th: interleaved(warp_count_kernel, n, [mesh.id, o, d], [wcnt], th, dev)  # noqa: E731
    sp = speed(ours, theirs, n, args.repeats, modes)
    bc = wp.empty(m, dtype=int, device=dev)
    brute_s = timed_once(lambda: wp.launch(brute_count_kernel, m,  # noqa: E731
                                           [h.tris, scene.num_triangles, o[:m], d[:m], bc], device=dev), dev)
    sp["1T"]["brute_qps"] = m / brute_s
    bc = bc.numpy()
    q["count_hits"] = dict(sp, err_ours=int((cnt.numpy()[:m] != bc).sum()), err_ref=int((wcnt.numpy()[:m] != bc).sum()),
                           err_unit=f"rays miscounted of {m}", agree_ref=float(np.mean(cnt.numpy() == wcnt.numpy())))

    if closed:
        P = sets["box"]
        p = wp.array(P, dtype=wp.vec3, device=dev)
        ins, casts, wpar = (wp.empty(n, dtype=int, device=dev) for _ in range(3))
        # oracle on the subset: float64 winding number, judged away from the surface
        wn = wp.empty(m, dtype=wp.float64, device=dev)
        wp.launch(brute_winding_kernel, m, [verts, scene.num_triangles, p[:m], wn], device=dev)
        bd = wp.empty(m, dtype=float, device=dev)
        wp.launch(QK.brute_closest_point_kernel, m, [h.tris, h.prim_idx, scene.num_triangles, p[:m], bd,
                                                     wp.empty(m, dtype=int, device=dev)], device=dev)
        truth = np.rint(wn.numpy()).astype(int) % 2 == 1
        certain = bd.numpy() > 2.0**-16 * (np.abs(P[:m]).max(axis=1) + np.abs(scene.vertices).max())
        ours = lambda th: interleaved(QK.contains_kernel, n, [h, p, tree], [ins, casts], th, dev)  # noqa: E731
        theirs = lambda th: interleaved(warp_parity_kernel, n, [mesh.id, p], [wpar], th, dev)  # noqa: E731
        sp = speed(ours, theirs, n, args.repeats, modes)
        ours_in = ins.numpy() != 0
        q["contains vs 1-ray parity"] = dict(
            sp, err_ours=int((certain & (ours_in[:m] != truth)).sum()),
            err_ref=int((certain & ((wpar.numpy()[:m] != 0) != truth)).sum()),
            err_unit=f"wrong of {int(certain.sum())} certain", agree_ref=float(np.mean(ours_in == (wpar.numpy() != 0))),
            casts_hist=np.bincount(casts.numpy(), minlength=9).tolist())
        wsd, wins = wp.empty(n, dtype=float, device=dev), wp.empty(n, dtype=int, device=dev)
        theirs = lambda th: interleaved(warp_winding_kernel, n, [mesh.id, p], [wsd, wins], th, dev)  # noqa: E731
        sp = speed(ours, theirs, n, args.repeats, modes)
        q["contains vs winding number"] = dict(
            sp, err_ours=int((certain & (ours_in[:m] != truth)).sum()),
            err_ref=int((certain & ((wins.numpy()[:m] != 0) != truth)).sum()),
            err_unit=f"wrong of {int(certain.sum())} certain", agree_ref=float(np.mean(ours_in == (wins.numpy() != 0))))
        out = {k: wp.empty(n, dtype=t, device=dev) for k, t in
               (("dist", float), ("prim", int), ("u", float), ("v", float), ("point", wp.vec3), ("inside", int),
                ("visits", int), ("tests", int))}
        ours = lambda th: interleaved(QK.closest_point_kernel, n, [h, p, float("inf"), tree, 1],  # noqa: E731
                                      [out[k] for k in ("dist", "prim", "u", "v", "point", "inside", "visits",
                                                        "tests")], th, dev)
        sp = speed(ours, theirs, n, args.repeats, modes)
        ref_sd = np.where(truth, -1.0, 1.0) * bd.numpy()
        c = certain
        q["signed_distance vs winding number"] = dict(
            sp, err_ours=float(np.abs(out["dist"].numpy()[:m][c] - ref_sd[c]).max()),
            err_ref=float(np.abs(wsd.numpy()[:m][c] - ref_sd[c]).max()), err_unit="abs signed distance (certain)",
            agree_ref=float(np.mean(np.sign(out["dist"].numpy()) == np.sign(wsd.numpy()))))
    return res


# ---------------------------------------------------------------- report


def git_commit():
    """The commit, marked when tracked files differ from it (benchmark.py's rule)."""
    from benchmark import git_commit as commit, git_dirty

    c = commit() or "unknown"
    return c + (" (uncommitted changes)" if git_dirty() else "")


def g(x):
    if isinstance(x, float):
        if x == 0:
            return "0"
        return f"{x:.3g}"
    return str(x)


def xb(r):
    b = r["1T"].get("brute_qps")
    return f"{r['1T']['ours_qps'] / b:.0f}x" if b else "-"


def markdown(result):
    lines = [f"Device `{result['device']}` ({result['cpu']}, {result['threads']} threads), Warp {result['warp']}, "
             f"commit {result['commit']}; {result['points']} queries per row, median of {result['repeats']}, "
             f"errors on {result['subset']} of them.", "",
             "| scene | query | ours 1T Mq/s | wp.Mesh 1T Mq/s | ×wp.Mesh 1T | ×wp.Mesh allT | ×brute 1T | "
             "tests/query | max error ours / wp.Mesh vs brute force | agree with wp.Mesh |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for sc in result["scenes"]:
        first = True
        for name, r in sc["queries"].items():
            label = f"{sc['scene']} ({sc['triangles']:,} tris{', closed' if sc['closed'] else ''})" if first else ""
            first = False
            lines.append(f"| {label} | {name} | {r['1T']['ours_qps'] / 1e6:.3g} | {r['1T']['ref_qps'] / 1e6:.3g} | "
                         f"{r['1T']['ratio']:.2f}x | {r['allT']['ratio']:.2f}x | {xb(r)} | "
                         f"{g(r.get('tests_per_query', '-'))} | "
                         f"{g(r['err_ours'])} / {g(r['err_ref'])} ({r['err_unit']}) | {100 * r['agree_ref']:.2f} % |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=DEFAULT_SCENES)
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--subset", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None, help="JSON file for every number")
    args = ap.parse_args(argv)
    args.subset = min(args.subset, args.points)
    dev = wp.get_device(args.device)
    result = {"device": str(dev), "cpu": platform.processor() or platform.machine(),
              "threads": parallel.default_threads(), "warp": wp.__version__, "commit": git_commit(),
              "points": args.points, "repeats": args.repeats, "subset": args.subset, "seed": args.seed,
              "command": " ".join([os.path.basename(sys.executable), "bench/queries.py"] + (argv or sys.argv[1:])),
              "scenes": []}
    try:
        with open("/proc/cpuinfo") as f:
            result["cpu"] = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    for name in args.scenes:
        t = time.perf_counter()
        result["scenes"].append(bench_scene(resolve_scene(name), args, dev))
        print(f"[{name}: {time.perf_counter() - t:.1f} s]", file=sys.stderr)
    md = markdown(result)
    print(md)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(dict(result, markdown=md), f, indent=1)


if __name__ == "__main__":
    main()
