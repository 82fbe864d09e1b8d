"""trace() against trace_device() on the same 640x480 camera rays (wp.array inputs on the device), one
thread: the cost of validation and result wrapping.  python bench/trace_overhead.py [MESH]"""
import sys
import time

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING

import warp_accel as wa  # noqa: E402
from warp_accel import rays  # noqa: E402

path = sys.argv[1] if len(sys.argv) > 1 else f"{wa.scenes_dir()}/dabrovic_sponza.ply"
s = wa.load_scene(path)
o, d = rays.camera_rays(s, 640, 480)
a = wa.build(s, "bvh")
n = len(o)
O = wp.array(o, dtype=wp.vec3)
D = wp.array(d, dtype=wp.vec3)


def t(f, k=9):
    f()
    ts = []
    for _ in range(k):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


T0 = wp.zeros(n, dtype=float)
T1 = wp.full(n, np.inf, dtype=float)
out = {k: wp.empty(n, dtype=(float if k in "tuv" else int)) for k in ["t", "prim", "u", "v", "cost", "tests"]}
dev = t(lambda: a.trace_device(O, D, T0, T1, False, out, 1))
val = t(lambda: a.trace(O, D, threads=1))
nov = t(lambda: a.trace(O, D, threads=1, validate=False))
npy = t(lambda: a.trace(o, d, threads=1))
h = a.trace(O, D, threads=1)
reuse = t(lambda: a.trace(O, D, threads=1, out=h))
print(f"{path}: {n} rays, trace_device {n / dev / 1e6:.2f} MRay/s; trace(wp.array) {dev / val:.3f}x, "
      f"validate=False {dev / nov:.3f}x, out= reused {dev / reuse:.3f}x, trace(numpy) {dev / npy:.3f}x")
