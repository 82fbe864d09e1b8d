"""Scaling of warp_accel.distributed on a LocalCluster of worker processes (one thread each): views/s
against workers, and the overheads (scene shipping, per-worker build, per-task latency), beside the
same view tasks run in this process without Dask. Prints a markdown table and the fitted model;
writes every number to --out (JSON).

    python bench/dask_views.py [--scene default|room|PATH] [--kind bvh] [--views 96] [--repeats 5]
                                [--sizes 64x48 256x192 512x384] [--workers 1 2] [--out out/distributed.json]
"""

import argparse
import json
import logging
import os
import pickle
import platform
import statistics
import sys
import tempfile
import time

import numpy as np

# this file is named like Dask's own package: keep its folder off the path, or "import distributed"
# would find this script
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]

try:
    import warp_accel as wa
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    import warp_accel as wa

import warp as wp  # noqa: E402

from warp_accel import distributed as wd  # noqa: E402


def _noop(x):
    return x


def load_scene(name):
    from warp_accel.scenes.procedural import default_scene, make_scene

    if name == "default":
        return default_scene()
    if os.path.exists(name):
        return wa.load_scene(name)
    return make_scene(name)


def parse_size(s):
    w, h = s.lower().split("x")
    return int(w), int(h)


def local_rate(scene, kind, views, out_dir, repeats):
    """The workers' own task function, called in this process (no Dask): build once, then per view
    camera rays + trace (one thread) + the .npz write; the best of ``repeats`` passes."""
    ship, skey = wd._prepare_ship(scene, kind, None)
    wd._clear_task()  # a fresh build for every size
    t0 = time.perf_counter()
    wd._get_accels(ship, ("cpu",))
    build = time.perf_counter() - t0
    base = wd._run_description(skey, ship, ["cpu"], False, (), False, 0.0, float("inf"))
    opts = wd._Opts(devices=("cpu",), out_dir=out_dir, png=False, any_hit=False, fields=(), face_forward=False,
                    tmin=0.0, tmax=float("inf"), threads=1, meta=base, check_existing=False)
    wd._view_task(ship, views[0], opts)  # warm-up
    best = None
    for _ in range(repeats):
        per = []
        t0 = time.perf_counter()
        for v in views:
            per.append(wd._view_task(ship, v, opts)["seconds"])
        wall = time.perf_counter() - t0
        if best is None or wall < best[0]:
            best = (wall, per)
    wall, per = best
    return {"build_seconds": build, "views_per_s": len(views) / wall, "view_seconds": wall / len(views),
            "trace_seconds": statistics.mean(p["trace"] for p in per),
            "rays_seconds": statistics.mean(p["rays"] for p in per),
            "write_seconds": statistics.mean(p["write"] for p in per),
            "ship_bytes": len(pickle.dumps(ship, protocol=pickle.HIGHEST_PROTOCOL))}


def task_latency(client, n_seq=30, n_par=400):
    lat = []
    for i in range(n_seq):  # one trivial task at a time: the round trip client -> scheduler -> worker -> client
        t0 = time.perf_counter()
        client.submit(_noop, i, pure=False).result()
        lat.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    client.gather(client.map(_noop, range(n_par), pure=False))
    return {"round_trip_ms": 1e3 * statistics.median(lat), "trivial_tasks_per_s": n_par / (time.perf_counter() - t0)}


def broadcast_bandwidth(client, nbytes=64 * 2**20):
    data = np.random.default_rng(0).integers(0, 255, nbytes, dtype=np.uint8)
    t0 = time.perf_counter()
    f = client.scatter(data, broadcast=True, hash=False)
    secs = time.perf_counter() - t0
    f.release()
    return {"bytes": nbytes, "seconds": secs, "MiB_per_s_per_copy": nbytes * len(client.nthreads()) / secs / 2**20}


def cluster_rows(scene, kind, sizes, n_views, n_workers, tmp, repeats):
    from dask.distributed import Client, LocalCluster

    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.ERROR)
    client = Client(cluster)
    client.wait_for_workers(n_workers)
    startup = time.perf_counter() - t0
    try:
        # imports, Warp initialisation and kernel loading on every worker, on a throw-away scene
        from warp_accel.scenes.procedural import make_scene

        warm = make_scene("sphere", subdivisions=1)
        wd.trace_views(client, warm, kind, wd.orbit_views(warm, 2 * n_workers, 16, 12), progress=False)
        out = {"workers": n_workers, "startup_seconds": startup, "latency": task_latency(client),
               "broadcast": broadcast_bandwidth(client), "sizes": {}}
        for k, (w, h) in enumerate(sizes):
            views = wd.orbit_views(scene, n_views, w, h, prefix=f"s{w}x{h}_")
            runs = {}
            for mode in ("npz", "memory"):
                for rep in range(repeats):  # the best pass: the machine is shared
                    od = os.path.join(tmp, f"w{n_workers}_{w}x{h}_{mode}{rep}") if mode == "npz" else None
                    r = wd.trace_views(client, scene, kind, views, out_dir=od, progress=False)
                    ts = r.task_seconds
                    got = {"seconds": r.seconds, "views_per_s": n_views / r.seconds["trace"],
                           "builds": {a: b["build_seconds"] for a, b in r.builds.items()},
                           "task_total_seconds": ts["total"] / ts["count"],
                           "task_trace_seconds": ts["trace"] / ts["count"]}
                    if k == 0 and mode == "npz" and rep == 0:
                        first = got  # the cold run: shipping and the per-worker build
                    if mode not in runs or got["views_per_s"] > runs[mode]["views_per_s"]:
                        runs[mode] = got
            npz = runs["npz"]
            # worker-seconds per view beyond the task's own work: scheduling, transfer, the client loop
            npz["overhead_ms"] = 1e3 * (n_workers / npz["views_per_s"] - npz["task_total_seconds"])
            out["sizes"][f"{w}x{h}"] = runs
            if k == 0:
                out["ship_seconds"] = first["seconds"]["ship"]
                out["build_seconds"] = max(first["builds"].values())
                out["build_wall_seconds"] = first["seconds"]["build"]
        return out
    finally:
        client.close()
        cluster.close()


def model(rows, sizes, ship_bytes):
    """Per-view time a + b * rays fitted to the 1-worker tasks' own times (measured in the same runs
    as the overhead), the per-view overhead of the 1-worker runs (scheduler and client on the other
    core), the shipping rate of the 64 MiB broadcast, and the break-even points they imply."""
    one = min(rows, key=lambda x: x["workers"])
    big = max(rows, key=lambda x: x["workers"])
    keys = [f"{w}x{h}" for w, h in sizes]
    r = np.array([w * h for w, h in sizes], dtype=np.float64)
    t = np.array([one["sizes"][k]["npz"]["task_total_seconds"] for k in keys])
    b, a = np.polyfit(r, t, 1) if len(r) > 1 else (t[0] / r[0], 0.0)
    over = float(np.mean([max(one["sizes"][k]["npz"]["overhead_ms"], 0.0) for k in keys])) / 1e3
    eff = (big["sizes"][keys[-1]]["npz"]["views_per_s"] / one["sizes"][keys[-1]]["npz"]["views_per_s"]) / \
        (big["workers"] / one["workers"]) if big is not one else 1.0
    bw = one["broadcast"]["bytes"] / one["broadcast"]["seconds"]  # bytes/s into one worker
    tv = a + b * r[-1]
    w = big["workers"]
    gain = tv * (1 - 1 / w) - over / w  # seconds saved per view by w workers over one process
    return {"a_seconds": float(a), "b_seconds_per_ray": float(b), "overhead_seconds": over,
            "efficiency_measured": float(eff), "ship_bytes": ship_bytes, "ship_seconds": big["ship_seconds"],
            "ship_bandwidth_bytes_per_s": float(bw), "view_rays": int(r[-1]), "view_seconds": float(tv),
            "workers": w, "break_even_views": float(big["ship_seconds"] / gain) if gain > 0 else None,
            "rays_per_task_for_10pct_overhead": float(max(10 * over - a, 0.0) / b) if b > 0 else None}


def markdown(result):
    """The scaling table and the model's figures, from the JSON alone."""
    info, local, rows, m = result["info"], result["local"], result["clusters"], result["model"]
    sizes = [parse_size(x) for x in info["sizes"]]
    L = [f"{info['scene']} ({info['triangles']:,} triangles), {info['kind']}, {info['views']} orbit views per size, "
         f"{info['cores']} cores, Warp {info['warp']}, Dask {info['dask']}, {info['date']}; LocalCluster of processes, "
         f"1 thread each; a view = camera rays + trace (1 thread) + its .npz written (or sent back: 'to client'); "
         f"best of the repeats; load average {info['load_average_1min'][0]:.1f} before, "
         f"{info['load_average_1min'][1]:.1f} after", "",
         "| workers | view size | views/s (.npz) | views/s (to client) | × 1 worker | task latency ms | "
         "overhead ms/view | ship s | build s (per worker) | cluster start s |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for w, h in sizes:
        key = f"{w}x{h}"
        lo = local[key]
        L.append(f"| local, no Dask | {key} | {lo['views_per_s']:.1f} | - | - | - | - | - | "
                 f"{lo['build_seconds']:.3f} | - |")
        base = None
        for row in rows:
            sz = row["sizes"][key]
            rate = sz["npz"]["views_per_s"]
            base = base or rate
            L.append(f"| {row['workers']} | {key} | {rate:.1f} | {sz['memory']['views_per_s']:.1f} | "
                     f"{rate / base:.2f}x | {row['latency']['round_trip_ms']:.1f} | {sz['npz']['overhead_ms']:.1f} | "
                     f"{row['ship_seconds']:.3f} | {row['build_seconds']:.3f} | {row['startup_seconds']:.1f} |")
    L.append("")
    lo = local[f"{sizes[-1][0]}x{sizes[-1][1]}"]
    L.append(f"Shipped object {lo['ship_bytes'] / 2**20:.2f} MiB; broadcast of 64 MiB: "
             + ", ".join(f"{r['workers']} workers {r['broadcast']['seconds']:.2f} s" for r in rows)
             + "; trivial tasks/s: " + ", ".join(f"{r['workers']} workers {r['latency']['trivial_tasks_per_s']:.0f}"
                                                 for r in rows) + ".")
    be = m["break_even_views"]
    rt = m["rays_per_task_for_10pct_overhead"]
    L.append(f"Model: view task = {m['a_seconds'] * 1e3:.2f} ms + {m['b_seconds_per_ray'] * 1e9:.1f} ns x rays "
             f"(1 worker); overhead {m['overhead_seconds'] * 1e3:.1f} ms/view; {m['workers']} workers measured at "
             f"efficiency {m['efficiency_measured']:.2f}; ship {m['ship_seconds']:.3f} s, broadcast "
             f"{m['ship_bandwidth_bytes_per_s'] / 2**20:.0f} MiB/s; break-even "
             f"{'never' if be is None else f'{be:.1f} views'} of {m['view_rays']} rays on {m['workers']} independent "
             f"workers; overhead <= 10% from {'-' if rt is None else f'{rt:,.0f}'} rays per task.")
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="default", help="default (the demo room, ~30K triangles), a procedural "
                                                       "scene name, or a mesh file")
    ap.add_argument("--kind", default="bvh")
    ap.add_argument("--views", type=int, default=96)
    ap.add_argument("--sizes", nargs="+", default=["64x48", "256x192", "512x384"])
    ap.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--repeats", type=int, default=5, help="passes per measurement; the best is kept")
    ap.add_argument("--out", default="out/distributed.json")
    args = ap.parse_args(argv)
    wp.config.quiet = True  # this script's own choice
    scene = load_scene(args.scene)
    sizes = [parse_size(s) for s in args.sizes]
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="wa-dist-bench-") as tmp:
        local = {}
        for w, h in sizes:
            views = wd.orbit_views(scene, args.views, w, h, prefix=f"l{w}x{h}_")
            od = os.path.join(tmp, f"local_{w}x{h}")
            os.makedirs(od)
            local[f"{w}x{h}"] = local_rate(scene, args.kind, views, od, args.repeats)
        rows = [cluster_rows(scene, args.kind, sizes, args.views, n, tmp, args.repeats) for n in args.workers]
    m = model(rows, sizes, local[args.sizes[0]]["ship_bytes"])
    info = {"scene": scene.name, "triangles": scene.num_triangles, "kind": args.kind, "views": args.views,
            "sizes": args.sizes, "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "warp": wp.config.version, "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d %H:%M"), "load_average_1min": [load_before, os.getloadavg()[0]]}
    import dask

    info["dask"] = dask.__version__
    result = {"info": info, "local": local, "clusters": rows, "model": m}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)

    with open(os.path.splitext(args.out)[0] + ".md", "w") as f:
        f.write(markdown(result))
    print(markdown(result))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
