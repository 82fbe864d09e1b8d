"""Multi-thread scaling of CPU tracing: MRay/s with one thread and with all threads, per kind, on the
same rays (median of --repeats after a warm-up).

    python bench/scaling.py [--scene PATH] [--width 512 --height 384] [--repeats 9]
"""

import argparse
import os
import statistics
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import warp_accel as wa  # noqa: E402
from warp_accel import rays as R  # noqa: E402
from warp_accel.parallel import default_threads  # noqa: E402

from benchmark import RaySet, time_trace  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default=os.path.join(wa.scenes_dir(), "dabrovic_sponza.ply"))
    ap.add_argument("--inside", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--kinds", nargs="*", default=[k for k in wa.kinds() if k != "brute_force"])
    args = ap.parse_args(argv)
    scene = wa.load_scene(args.scene)
    o, d = R.camera_rays(scene, args.width, args.height, inside=args.inside)
    rs = RaySet("primary", o, d, None, False, "cpu")
    th = default_threads()
    print(f"{scene.name}: {len(o)} primary rays, {th} threads, median of {args.repeats}")
    print(f"| kind | 1 thread MRay/s | {th} threads MRay/s | scaling |")
    print("|---|---|---|---|")
    ratios = []
    for kind in args.kinds:
        accel = wa.build(scene, kind)
        t1 = time_trace(accel, rs, 1, args.repeats)
        tn = time_trace(accel, rs, th, args.repeats)
        ratios.append(t1 / tn)
        print(f"| {kind} | {len(o) / t1 / 1e6:.2f} | {len(o) / tn / 1e6:.2f} | {t1 / tn:.2f}x |")
    print(f"geometric mean scaling {statistics.geometric_mean(ratios):.2f}x")


if __name__ == "__main__":
    main()
