"""Command line: python -m warp_accel {render,bench,info,params} ...  (see --help of each)."""

import argparse
import os
import sys
import time


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


def _load(path):
    import warp_accel as wa

    if not os.path.exists(path):
        raise SystemExit(f"error: {path}: no such file")
    try:
        return wa.load_scene(path)
    except (ValueError, TypeError) as e:
        raise SystemExit(f"error: {e}")


def _inside(scene):
    """View from inside (an interior) or from outside (an object): warp_accel.classify."""
    import warp_accel as wa
    from warp_accel.classify import classify

    return classify(scene, wa.build(scene, "bvh"))["class"] == "interior"


def cmd_info(args):
    import numpy as np

    scene = _load(args.mesh)
    tv = scene.tri_vertices.astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1)
    lo, hi = scene.bounds
    inside = _inside(scene)
    print(f"file        {args.mesh}")
    print(f"triangles   {scene.num_triangles}")
    print(f"vertices    {scene.vertices.shape[0]}")
    print(f"meshes      {len(scene.mesh_names)}")
    print(f"bounds      {lo.tolist()} -> {hi.tolist()}")
    print(f"degenerate  {int((area == 0).sum())} zero-area triangles")
    print(f"class       {'interior (view from inside)' if inside else 'object (view from outside)'}")
    # measured on the shared scenes (README Results): the irregular grid for interiors, the BVH
    # otherwise and for dynamic scenes (fastest build)
    print(f"suggested   {'irregular_grid' if inside and scene.num_triangles > 10000 else 'bvh'}")


def cmd_render(args):
    import numpy as np

    import warp_accel as wa
    from warp_accel import picture, rays

    scene = _load(args.mesh)
    if args.kind not in wa.kinds():
        raise SystemExit(f"error: unknown kind {args.kind!r}; known: {', '.join(wa.kinds())}")
    inside = _inside(scene) if args.inside is None else args.inside
    _log(f"building {args.kind} over {scene.num_triangles} triangles ...")
    t = time.perf_counter()
    accel = wa.build(scene, args.kind)
    _log(f"built in {time.perf_counter() - t:.2f} s; tracing {args.width}x{args.height} rays ...")
    o, d = rays.camera_rays(scene, args.width, args.height, inside=inside)
    t = time.perf_counter()
    hits = accel.trace(o, d)
    dt = time.perf_counter() - t
    vmax = float(np.percentile(hits.cost, 99)) or 1.0
    picture.write_png(args.out, [(f"{args.kind} on {os.path.basename(args.mesh)}",
                                  picture.shade(scene, hits, d, args.width, args.height),
                                  picture.heat(hits.cost, vmax, args.width, args.height), float(hits.cost.mean()))],
                      args.width, args.height, vmax)
    _log(f"{len(o) / dt / 1e6:.2f} MRay/s (all threads, incl. transfers); wrote {args.out}")


def cmd_bench(args):
    import subprocess

    script = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench", "benchmark.py")
    if not os.path.exists(script):
        raise SystemExit("error: bench/benchmark.py is part of the source tree, not of an installed package")
    for m in args.mesh:
        _load(m)  # clear error before the long run
    cmd = [sys.executable, script] + sum((["--scene", m] for m in args.mesh), []) + ["--out", args.out]
    if args.quick:
        cmd.append("--quick")
    if args.kinds:
        cmd += ["--kinds"] + args.kinds
    raise SystemExit(subprocess.call(cmd))


def cmd_params(args):
    import warp_accel as wa
    from warp_accel.params import markdown_table

    print(markdown_table({k: wa.accel._REGISTRY[k] for k in wa.kinds()}), end="")


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m warp_accel", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="shaded picture + per-pixel cost heatmap of one structure")
    r.add_argument("mesh")
    r.add_argument("--kind", default="bvh")
    r.add_argument("--out", default="render.png")
    r.add_argument("--width", type=int, default=320)
    r.add_argument("--height", type=int, default=240)
    g = r.add_mutually_exclusive_group()
    g.add_argument("--inside", dest="inside", action="store_true", default=None, help="view from inside")
    g.add_argument("--outside", dest="inside", action="store_false", help="view from outside")
    b = sub.add_parser("bench", help="the multi-view benchmark on these meshes (bench/benchmark.py)")
    b.add_argument("mesh", nargs="+")
    b.add_argument("--out", default="out/bench")
    b.add_argument("--quick", action="store_true")
    b.add_argument("--kinds", nargs="*")
    i = sub.add_parser("info", help="triangles, bounds, degenerate count, suggested structure")
    i.add_argument("mesh")
    sub.add_parser("params", help="every kind's build parameters as a markdown table (the README's)")
    args = p.parse_args(argv)
    {"render": cmd_render, "bench": cmd_bench, "info": cmd_info, "params": cmd_params}[args.cmd](args)


if __name__ == "__main__":
    main()
