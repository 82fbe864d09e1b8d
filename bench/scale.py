"""Scaling with scene size: every kind built on 10K .. 30M triangles, each build in a fresh process.

    python bench/scale.py                       # sizes 10K 100K 1M 3M 10M 30M, all kinds, out/scale
    python bench/scale.py --quick               # 10K and 100K only (smoke run)
    python bench/scale.py --sizes 1M 3M --kinds bvh kdtree --max-build-seconds 60 --out out/scale

Two scene families, both generated with numpy (seeded, the same scene in every process):
- ``instanced``: a lattice of flattened copies of shared meshes ($WARP_ACCEL_SCENES: utah_teapot,
  white_birch, stanford_bunny, igea, cycloidal; only those with at most N/2 triangles, cycled in that
  order), each scaled to its lattice cell, turned about y and jittered; the last copy is cut to give
  exactly N triangles.
- ``soup``: N random triangles in a cube, their size ~ 1/sqrt(N) so that the total area (the number
  of triangles a ray crosses) is the same at every N.

Per (family, N, kind), in a child process: build time (accel.stats, module loading excluded),
``accel.memory_bytes()`` per triangle, the build's peak RSS growth (VmHWM reset before the build,
via /proc/self/clear_refs; else ru_maxrss), MRay/s of primary camera rays (--rays, all threads,
median of 3 after a warm-up; 1 when a trace takes > 1 s), hit rate, and agreement with warp_mesh
(interval "exact") on the same rays: same hit/miss and t within 1e-5 x diagonal; disagreements
judged by the float64 oracle (wa.compare) up to 1M triangles. brute_force is built at every N but
traced only up to 100K triangles (O(N) per ray), on every k-th ray beyond 1e9 ray-triangle tests.

Memory: each kind with a budget parameter (max_memory_bytes) gets --budget-fraction (0.6) of
MemAvailable (/proc/meminfo) read in the child after the scene is made; a refusal is a row
("refused: <message>"). A child that dies is a row with its exit code or signal. The parent waits
while MemAvailable is below --min-free-gib and kills a child (row "killed by watchdog") when it
falls below --kill-free-gib or when the build's RSS growth passes 1.15 x its budget (kinds without
a budget parameter: the same limit), so a build that outgrows its budget does not take the machine
down. Children get oom_score_adj 1000: the kernel's OOM killer picks them before other work.

Time: once a kind's build took longer than --max-build-seconds, its larger sizes are "skipped:
projected too slow" (the projection from the kind's fitted exponent), but each is still started
as a refusal probe: a refusal there is recorded as such, a build that starts is stopped after
--probe-seconds of building (so every kind shows whether its budget refuses 30M).

Writes OUT/scale.json (every row, device, Warp version, CPUs, date), OUT/scale.md and, with
matplotlib (extra "report"), OUT/scale.png: log-log build time, memory/triangle and MRay/s vs N, one
line per kind, the fitted power-law exponent in the legend. Child logs: --logs (out/scale-logs).
--commit REV measures a git archive of REV instead of the working tree (others may edit it during a
run); --report JSON rewrites scale.md / scale.png from an earlier scale.json."""

import argparse
import datetime
import json
import math
import os
import platform
import signal
import statistics
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, REPO)
sys.path.insert(0, HERE)
from machine import cpu_model  # noqa: E402

DEFAULT_SIZES = ["10K", "100K", "1M", "3M", "10M", "30M"]
QUICK_SIZES = ["10K", "100K"]
FAMILIES = ["instanced", "soup"]
OBJECTS = ["utah_teapot", "white_birch", "stanford_bunny", "igea", "cycloidal"]
BRUTE_TRACE_MAX = 100_000
BRUTE_TEST_MAX = 10**9  # ray x triangle tests per brute-force trace (~10 s on 2 threads)
ORACLE_MAX_TRIS = 1_000_000  # the float64 oracle holds ~300 B/triangle and scans all of them per ray
ORACLE_MAX_RAYS = 20
SOUP_SIZE = 10.0  # triangle extent x sqrt(N) / box side: most rays through the box hit
CAMERA_FILL = 0.75  # eye distance in units of the distance where the bounding sphere fits the view
GIB = 2**30
OVER_BUDGET_KILL = 1.15  # the watchdog stops a build whose RSS growth passes this x its budget
PROBE_SECONDS = 20.0  # a size projected too slow is still started, to see whether the budget refuses it


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def parse_size(s):
    s = str(s).strip().upper()
    mult = {"K": 10**3, "M": 10**6, "G": 10**9}.get(s[-1:], 1)
    return int(round(float(s[:-1] if mult > 1 else s) * mult))


def fmt_n(n):
    for unit, m in (("M", 10**6), ("K", 10**3)):
        if n >= m and n % (m // 10) == 0:
            v = n / m
            return f"{v:g}{unit}"
    return str(n)


def meminfo():
    out = {}
    with open("/proc/meminfo") as f:
        for line in f:
            k, v = line.split(":", 1)
            out[k] = int(v.split()[0]) * 1024
    return out


def mem_available():
    return meminfo()["MemAvailable"]


def proc_status(pid="self"):
    """VmRSS and VmHWM in bytes (None where unreadable: the process is gone)."""
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("VmRSS:", "VmHWM:")):
                    k, v = line.split(":", 1)
                    out[k] = int(v.split()[0]) * 1024
    except OSError:
        return {}
    return out


# ---------------------------------------------------------------- scenes (numpy, seeded)

def scenes_dir():
    """$WARP_ACCEL_SCENES or ../shared/scenes beside the repository (as wa.scenes_dir, which would look
    beside a --commit snapshot instead)."""
    return os.environ.get("WARP_ACCEL_SCENES") or os.path.normpath(os.path.join(REPO, "..", "shared", "scenes"))


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def instanced_scene(n, seed=0):
    """(V, F, info): lattice of copies of shared meshes, exactly n triangles."""
    import warp_accel as wa

    rng = np.random.default_rng(seed)
    objs = {}
    for name in OBJECTS:
        s = wa.load_scene(os.path.join(scenes_dir(), name + ".ply"))
        objs[name] = (s.vertices.astype(np.float64), s.faces)
    names = [k for k in OBJECTS if len(objs[k][1]) <= n // 2] or [OBJECTS[0]]
    plan, left = [], n
    while left > 0:
        name = names[len(plan) % len(names)]
        take = min(left, len(objs[name][1]))
        plan.append((name, take))
        left -= take
    # the smallest near-cubic lattice that holds the copies (few empty cells)
    c = len(plan)
    kx = max(1, math.ceil(c ** (1.0 / 3.0) - 1e-9))
    ky = max(1, math.ceil(math.sqrt(c / kx) - 1e-9))
    kz = max(1, math.ceil(c / (kx * ky)))
    nv = sum(len(objs[name][0]) for name, _ in plan)
    V = np.empty((nv, 3), np.float32)
    F = np.empty((n, 3), np.int32)
    vb = fb = 0
    for i, (name, take) in enumerate(plan):
        v, f = objs[name]
        lo, hi = v.min(axis=0), v.max(axis=0)
        scale = 0.95 / float((hi - lo).max()) * rng.uniform(0.8, 1.0)
        cell = np.array([i % kx, (i // kx) % ky, i // (kx * ky)], np.float64)
        centre = cell + 0.5 + rng.uniform(-0.05, 0.05, 3)
        w = ((v - 0.5 * (lo + hi)) * scale) @ _rot_y(rng.uniform(0, 2 * math.pi)).T + centre
        V[vb:vb + len(v)] = w
        F[fb:fb + take] = f[:take] + vb
        vb += len(v)
        fb += take
    counts = {name: sum(1 for p in plan if p[0] == name) for name in names}
    return V, F, {"copies": len(plan), "lattice": [kx, ky, kz], "objects": counts}


def soup_scene(n, seed=0):
    """(V, F, info): n random triangles in [0, 1]^3, vertices unshared."""
    rng = np.random.default_rng(seed)
    size = SOUP_SIZE / math.sqrt(n)
    V = np.empty((n, 3, 3), np.float32)
    chunk = 1 << 22  # bounded float64 temporaries
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        c = rng.random((b - a, 1, 3)) * (1.0 - size) + 0.5 * size
        V[a:b] = c + (rng.random((b - a, 3, 3)) - 0.5) * size
    F = np.arange(3 * n, dtype=np.int32).reshape(n, 3)
    return V.reshape(-1, 3), F, {"triangle_extent": size}


def make_scene(family, n, seed=0):
    return instanced_scene(n, seed) if family == "instanced" else soup_scene(n, seed)


def camera(lo, hi, fov=60.0, aspect=4.0 / 3.0, fill=CAMERA_FILL):
    """Outside view along a box diagonal (as rays.default_view, which is 1.1x farther: the whole
    bounding sphere in view; closer here so that more rays meet geometry; computed here because
    default_view scans the faces for the box, which costs seconds at 30M)."""
    c = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    half = math.radians(fov) / 2.0
    half = min(half, math.atan(math.tan(half) * aspect))
    back = np.array([1.0, 0.8, 1.2])
    return c + fill * radius / math.sin(half) * back / np.linalg.norm(back), c


# ---------------------------------------------------------------- one row, in a child process

def child(spec):
    # this process, not another worker's, is the one the kernel's OOM killer should pick
    try:
        with open("/proc/self/oom_score_adj", "w") as f:
            f.write("1000")
    except OSError:
        pass
    import resource

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    import warp_accel as wa
    from warp_accel import rays as R
    from warp_accel.parallel import default_threads

    family, n, kind = spec["family"], spec["n"], spec["kind"]
    row = {"family": family, "n": n, "kind": kind, "warp_accel_from": os.path.dirname(os.path.dirname(wa.__file__)),
           "load_average_before": os.getloadavg()}  # other workers share the CPUs: context for the timings
    t0 = time.perf_counter()
    V, F, info = make_scene(family, n, spec["seed"])
    lo, hi = V.min(axis=0).astype(np.float64), V.max(axis=0).astype(np.float64)
    scene = wa.Scene(V, F, name=f"{family}-{fmt_n(n)}")
    del V, F
    row.update(scene_info=info, scene_seconds=time.perf_counter() - t0, vertices=int(scene.vertices.shape[0]))
    cls = wa.accel._REGISTRY[kind]
    params = {}
    avail = mem_available()
    limit = int(spec["budget_fraction"] * avail)
    if "max_memory_bytes" in cls.defaults():
        params["max_memory_bytes"] = limit
    row.update(budget_param="max_memory_bytes" in params, params=params, mem_available_at_build=avail)

    # Warp's initialisation and the kind's kernel modules are loaded by a tiny build first, so the
    # peak measured below is the build's arrays, not the runtime's
    tiny = wa.Scene(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32), np.array([[0, 1, 2], [0, 1, 3]]))
    wa.build(tiny, kind, device="cpu")
    # peak RSS of the build alone: reset the high-water mark after the scene is made
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        row["peak_method"] = "VmHWM after clear_refs"
    except OSError:
        row["peak_method"] = "ru_maxrss (includes scene generation)"
    rss0 = proc_status()["VmRSS"]
    # tells the parent's watchdog where the build starts and what it may grow to
    with open(spec["result_path"] + ".pre", "w") as f:
        json.dump({"rss_before": rss0, "limit": limit, "t": time.time()}, f)
    tb = time.perf_counter()
    try:
        accel = wa.build(scene, kind, device="cpu", **params)
        open(spec["result_path"] + ".post", "w").close()
    except Exception as e:
        # ValueError / MemoryError naming the problem is the library's documented refusal; anything else is a bug
        import traceback

        status = "refused" if isinstance(e, (ValueError, MemoryError)) else "error"
        row.update(status=status, message=f"{type(e).__name__}: {e}", seconds_to_refusal=time.perf_counter() - tb,
                   peak_rss_growth_bytes=_peak() - rss0, traceback=traceback.format_exc()[-3000:])
        return row
    row.update(status="built", build_seconds=accel.stats["build_seconds"], build_wall_seconds=time.perf_counter() - tb,
               memory_bytes=accel.memory_bytes(), peak_rss_growth_bytes=_peak() - rss0,
               peak_live_bytes=accel.stats.get("peak_live_bytes"))
    row["over_budget"] = row["peak_rss_growth_bytes"] > limit
    row["memory_bytes_per_tri"] = row["memory_bytes"] / n
    row["peak_rss_growth_per_tri"] = row["peak_rss_growth_bytes"] / n
    row["stats"] = {k: v for k, v in accel.stats.items() if isinstance(v, (int, float, str))}

    if kind == "brute_force" and n > BRUTE_TRACE_MAX:
        row["trace"] = f"skipped: brute force is O(N) per ray, not traced above {BRUTE_TRACE_MAX} triangles"
        return row
    w = int(round(math.sqrt(spec["rays"] * 4.0 / 3.0)))
    h = -(-spec["rays"] // w)
    eye, target = camera(lo, hi, aspect=w / h)
    o, d = R.camera_rays(scene, w, h, eye=eye, target=target, device="cpu")
    if kind == "brute_force" and n * spec["rays"] > BRUTE_TEST_MAX:  # every k-th pixel: the same picture, fewer rays
        step = int(math.ceil(n * spec["rays"] / BRUTE_TEST_MAX))
        o, d = o[::step].copy(), d[::step].copy()
        row["ray_stride"] = step
    rs = RaySet(o, d)
    threads = default_threads()
    tw = time.perf_counter()
    rs.trace(accel, threads)  # warm-up
    times = [time.perf_counter() - tw]
    if times[0] < 1.0:  # a slow trace (brute force) is its own measurement: warm-up effects are small there
        times = []
        for _ in range(3):
            t = time.perf_counter()
            rs.trace(accel, threads)
            times.append(time.perf_counter() - t)
    sec = statistics.median(times)
    hits = rs.hits()
    hit = hits.prim != -1
    row.update(rays=len(o), threads=threads, trace_seconds=sec, mrays=len(o) / sec / 1e6,
               hit_rate=float(hit.mean()), mean_cost=float(hits.cost.mean()))
    ref_path = spec["ref_path"]
    if kind == "warp_mesh":
        np.savez(ref_path, t=hits.t, prim=hits.prim, u=hits.u, v=hits.v, cost=hits.cost)
    elif os.path.exists(ref_path):
        ref = dict(np.load(ref_path))
        ref = {k: v[::row.get("ray_stride", 1)] for k, v in ref.items()}
        row["agreement"] = agreement(wa, scene, hits, ref, o, d, lo, hi, n)
    else:
        row["agreement"] = None
    row["max_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    row["load_average_after"] = os.getloadavg()
    return row


def _mib(nbytes):
    return "-" if not nbytes else f"{nbytes / 2**20:.0f}"


def _peak():
    import resource

    st = proc_status()
    return st.get("VmHWM") or resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def agreement(wa, scene, hits, ref, o, d, lo, hi, n):
    """Same hit/miss and t within 1e-5 x diagonal (the benchmark's rule) on every ray; the oracle
    judges up to ORACLE_MAX_RAYS disagreements on scenes it can afford."""
    diag = float(np.linalg.norm(hi - lo))
    rt, rp = ref["t"], ref["prim"]
    a, b = hits.prim != -1, rp != -1
    with np.errstate(invalid="ignore"):
        dt = np.abs(hits.t.astype(np.float64) - rt) * np.linalg.norm(d.astype(np.float64), axis=1)
    hit_miss = a != b
    t_diff = a & b & (dt > 1e-5 * diag)
    bad = np.flatnonzero(hit_miss | t_diff)
    out = {"rays": int(len(o)), "agree_fraction": float(1.0 - len(bad) / len(o)), "hit_miss": int(hit_miss.sum()),
           "t_diff": int(t_diff.sum()), "prim_differs": int((a & b & (hits.prim != rp)).sum())}
    if len(bad) and n <= ORACLE_MAX_TRIS:
        idx = bad[:ORACLE_MAX_RAYS]
        sub = lambda h: wa.Hits(t=h["t"][idx], prim=h["prim"][idx], u=h["u"][idx], v=h["v"][idx], cost=h["cost"][idx])
        ours = {k: getattr(hits, k) for k in ("t", "prim", "u", "v", "cost")}
        c = wa.compare(sub(ours), sub(ref), scene, o[idx], d[idx])
        out["oracle"] = {"judged": int(len(idx)), "ours_wrong": c.ours_wrong, "ref_wrong": c.ref_wrong,
                         "ambiguous": c.ambiguous}
    return out


# ---------------------------------------------------------------- the parent: rows, skips, watchdog

class RaySet:
    """Rays and result arrays on the CPU device; trace() is what is timed (no validation or copies)."""

    def __init__(self, o, d):
        import warp as wp

        n = len(o)
        self.o = wp.array(o, dtype=wp.vec3, device="cpu")
        self.d = wp.array(d, dtype=wp.vec3, device="cpu")
        self.t0 = wp.zeros(n, dtype=float, device="cpu")
        self.t1 = wp.full(n, np.inf, dtype=float, device="cpu")
        self.out = {k: wp.empty(n, dtype=dt, device="cpu") for k, dt in
                    (("t", float), ("prim", int), ("u", float), ("v", float), ("cost", int), ("tests", int))}

    def trace(self, accel, threads):
        accel.trace_device(self.o, self.d, self.t0, self.t1, False, self.out, threads)

    def hits(self):
        import warp_accel as wa

        return wa.Hits(**{k: a.numpy().copy() for k, a in self.out.items()})


def _git(*a):
    try:
        return subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def git_commit(rev="HEAD"):
    return _git("rev-parse", "--short", rev)


def git_dirty():
    return bool(_git("status", "--porcelain", "--untracked-files=no"))


def snapshot(rev):
    """The package at ``rev`` laid out as installed (kernels/ and scenes/ inside warp_accel/), under
    out/scale-lib/<sha>; returns the directory to put first on sys.path."""
    sha = _git("rev-parse", rev)
    if not sha:
        raise SystemExit(f"--commit {rev}: not a git revision")
    dest = os.path.join(REPO, "out", "scale-lib", sha[:12])
    if not os.path.isdir(os.path.join(dest, "warp_accel")):
        tmp = dest + ".tmp"
        subprocess.run(["rm", "-rf", tmp], check=True)
        os.makedirs(tmp)
        arch = subprocess.run(["git", "archive", sha, "warp_accel", "kernels", "scenes"], cwd=REPO,
                              capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=arch, check=True)
        for sub in ("kernels", "scenes"):
            os.rename(os.path.join(tmp, sub), os.path.join(tmp, "warp_accel", sub))
        os.rename(tmp, dest)
    return dest


def fit_exponent(ns, ys, n_min=100_000):
    """Least-squares slope of log y on log N over the points with N >= n_min (all points when fewer
    than two are that large); None below two points."""
    pts = [(n, y) for n, y in zip(ns, ys) if y and y > 0]
    big = [p for p in pts if p[0] >= n_min]
    pts = big if len(big) >= 2 else pts
    if len(pts) < 2 or len({p[0] for p in pts}) < 2:
        return None
    x = np.log([p[0] for p in pts])
    y = np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def run_child(spec, args, logf):
    """Runs one row in a fresh interpreter; returns the row (a death becomes a row)."""
    res_path = os.path.join(args.logs, f"{spec['family']}-{fmt_n(spec['n'])}-{spec['kind']}.json")
    for x in (res_path, res_path + ".pre", res_path + ".post"):
        if os.path.exists(x):
            os.remove(x)
    spec = dict(spec, result_path=res_path)
    t0 = time.time()
    with open(logf, "w") as lf:
        p = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--child", json.dumps(spec)],
                             stdout=lf, stderr=subprocess.STDOUT, cwd=REPO)
        killed, stopped, max_rss, min_avail, pre = None, None, 0, mem_available(), None
        while p.poll() is None:
            time.sleep(0.25)
            avail = mem_available()
            min_avail = min(min_avail, avail)
            rss = proc_status(p.pid).get("VmRSS", 0)
            max_rss = max(max_rss, rss)
            if pre is None and os.path.exists(res_path + ".pre"):
                try:
                    with open(res_path + ".pre") as f:
                        pre = json.load(f)
                except (OSError, ValueError):  # being written
                    pre = None
            building = pre is not None and not os.path.exists(res_path + ".post")
            grown = rss - pre["rss_before"] if pre else 0
            if avail < args.kill_free_gib * GIB:
                killed = (f"killed by watchdog: MemAvailable fell to {avail / GIB:.2f} GiB "
                          f"(< --kill-free-gib {args.kill_free_gib}) with the child at {rss / GIB:.2f} GiB RSS")
            elif building and grown > OVER_BUDGET_KILL * pre["limit"] + 256 * 2**20:
                killed = (f"killed by watchdog: the build's RSS grew {grown / GIB:.2f} GiB, past "
                          f"{OVER_BUDGET_KILL:g} x its memory budget {pre['limit'] / GIB:.2f} GiB "
                          f"({'max_memory_bytes' if spec['budget_param'] else 'no budget parameter: the watchdog limit'})")
            elif time.time() - t0 > args.row_timeout:
                killed = f"killed by watchdog: row ran past --row-timeout {args.row_timeout} s"
            elif building and spec.get("probe_seconds") and time.time() - pre["t"] > spec["probe_seconds"]:
                stopped = time.time() - pre["t"]
            if killed or stopped:
                p.kill()
                p.wait()
                break
    wall = time.time() - t0
    base = {"family": spec["family"], "n": spec["n"], "kind": spec["kind"], "row_wall_seconds": wall,
            "parent_max_rss_bytes": max_rss, "min_mem_available": min_avail,
            "budget_param": spec["budget_param"], "params": {"max_memory_bytes": pre["limit"]} if pre and spec["budget_param"] else {}}
    if stopped:
        return dict(base, status="probed", stopped_after=stopped, build_rss_growth_at_stop=grown)
    if killed:
        return dict(base, status="killed", message=killed, log_tail=_tail(logf))
    if p.returncode != 0 or not os.path.exists(res_path):
        rc = p.returncode
        how = f"signal {signal.Signals(-rc).name}" if rc < 0 else f"exit code {rc}"
        oom = " (SIGKILL: most likely the kernel's OOM killer)" if rc == -signal.SIGKILL else ""
        return dict(base, status="crashed", message=f"child died: {how}{oom}", returncode=rc, log_tail=_tail(logf))
    with open(res_path) as f:
        row = json.load(f)
    row.update(base)
    return row


def _tail(path, n=1500):
    try:
        with open(path, errors="replace") as f:
            return f.read()[-n:]
    except OSError:
        return ""


def wait_for_memory(args):
    """Blocks while MemAvailable < --min-free-gib (other workers); False after --max-wait seconds."""
    t0 = time.time()
    while mem_available() < args.min_free_gib * GIB:
        if time.time() - t0 > args.max_wait:
            return False
        log(f"    waiting: MemAvailable {mem_available() / GIB:.2f} GiB < {args.min_free_gib} GiB")
        time.sleep(15)
    return True


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=None, help="triangle counts, e.g. 10K 1M 30M")
    ap.add_argument("--kinds", nargs="+", default=None)
    ap.add_argument("--families", nargs="+", default=FAMILIES, choices=FAMILIES)
    ap.add_argument("--max-build-seconds", type=float, default=60.0,
                    help="skip a kind's larger sizes once one of its builds took longer")
    ap.add_argument("--probe-seconds", type=float, default=PROBE_SECONDS,
                    help="a size projected too slow is started anyway and stopped after this long building "
                         "(records whether the memory budget refuses it first)")
    ap.add_argument("--quick", action="store_true", help="10K and 100K only")
    ap.add_argument("--out", default="out/scale")
    ap.add_argument("--logs", default="out/scale-logs", help="child logs, results and warp_mesh reference hits")
    ap.add_argument("--rays", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budget-fraction", type=float, default=0.6, help="of MemAvailable, passed as max_memory_bytes")
    ap.add_argument("--min-free-gib", type=float, default=3.0, help="wait before a row while less is available")
    ap.add_argument("--kill-free-gib", type=float, default=1.0, help="kill a child when less is available")
    ap.add_argument("--max-wait", type=float, default=1200.0, help="seconds to wait for memory before skipping")
    ap.add_argument("--row-timeout", type=float, default=None, help="seconds (default 4 x max-build-seconds + 300)")
    ap.add_argument("--commit", default=None,
                    help="measure this commit (git archive into out/scale-lib/) instead of the working tree, "
                         "which others may be editing while the run goes on")
    ap.add_argument("--report", metavar="JSON", help="only rewrite scale.md / scale.png in --out from this scale.json")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.report:
        with open(args.report) as f:
            result = json.load(f)
        os.makedirs(args.out, exist_ok=True)
        write_outputs(result, args)
        return

    if args.child:
        spec = json.loads(args.child)
        if spec.get("lib"):
            sys.path.insert(0, spec["lib"])
        row = child(spec)
        with open(spec["result_path"], "w") as f:
            json.dump(row, f, default=_py)
        return

    args.lib, args.lib_desc = None, f"working tree of {REPO}" + (" (uncommitted changes)" if git_dirty() else "")
    if args.commit:
        args.lib = snapshot(args.commit)
        args.lib_desc = f"git archive of {git_commit(args.commit)} in {os.path.relpath(args.lib, REPO)}"
        sys.path.insert(0, args.lib)
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    import warp_accel as wa

    sizes = sorted({parse_size(s) for s in (args.sizes or (QUICK_SIZES if args.quick else DEFAULT_SIZES))})
    kinds = args.kinds or wa.kinds()
    kinds = ["warp_mesh"] + [k for k in kinds if k != "warp_mesh"]  # the reference comes first at every size
    if args.row_timeout is None:
        args.row_timeout = 4 * args.max_build_seconds + 300
    os.makedirs(args.out, exist_ok=True)
    os.makedirs(args.logs, exist_ok=True)
    mi = meminfo()
    result = {
        "command": "python bench/scale.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "device": f"cpu ({cpu_model()})", "cpu_count": os.cpu_count(), "threads": len(os.sched_getaffinity(0)),
        "warp_version": wp.config.version, "python": platform.python_version(), "commit": git_commit(),
        "library": args.lib_desc,
        "mem_total": mi["MemTotal"], "mem_available_at_start": mi["MemAvailable"],
        "load_average_at_start": os.getloadavg(), "nice": os.nice(0),
        "settings": {k: v for k, v in vars(args).items() if k != "child"}, "sizes": sizes, "kinds": kinds,
        "rows": [],
    }
    t_start = time.time()
    stop = {}  # (family, kind) -> why larger sizes are skipped
    for n in sizes:
        for family in args.families:
            for kind in kinds:
                key = (family, kind)
                prev = [r for r in result["rows"] if r["family"] == family and r["kind"] == kind]
                slow = None
                if key in stop and stop[key][0] == "dead":
                    row = dict(family=family, n=n, kind=kind, **stop[key][1])
                elif not wait_for_memory(args):
                    row = dict(family=family, n=n, kind=kind, status="skipped",
                               message=f"skipped: MemAvailable stayed below {args.min_free_gib} GiB")
                else:
                    spec = dict(family=family, n=n, kind=kind, seed=args.seed, rays=args.rays, lib=args.lib,
                                budget_fraction=args.budget_fraction,
                                budget_param="max_memory_bytes" in wa.accel._REGISTRY[kind].defaults(),
                                ref_path=os.path.join(args.logs, f"ref-{family}-{fmt_n(n)}.npz"))
                    if key in stop:
                        # too slow by projection: still started, to see whether the budget refuses it up front
                        slow = projection(stop[key][1], prev, n, args.max_build_seconds)
                        spec["probe_seconds"] = args.probe_seconds
                    log(f"[{(time.time() - t_start) / 60:5.1f} min] {family} {fmt_n(n)} {kind}"
                        f"{' (refusal probe)' if slow else ''} ...")
                    if kind == "warp_mesh" and os.path.exists(spec["ref_path"]):
                        os.remove(spec["ref_path"])
                    row = run_child(spec, args, os.path.join(args.logs, f"{family}-{fmt_n(n)}-{kind}.log"))
                    if slow and row["status"] == "probed":
                        row.update(status="skipped", projected_build_seconds=slow[0],
                                   message=f"{slow[1]}; the budget let it start (stopped after "
                                           f"{row['stopped_after']:.0f} s of building, RSS +"
                                           f"{row['build_rss_growth_at_stop'] / GIB:.2f} GiB)")
                    elif slow:
                        row["note"] = slow[1]
                    log("    " + row_summary(row))
                    if row["status"] in ("crashed", "killed"):
                        stop[key] = ("dead", {"status": "skipped", "message": f"skipped: the {fmt_n(n)} build "
                                                                              f"{row['status']} ({row['message']})"})
                    elif row["status"] == "built" and row["build_seconds"] > args.max_build_seconds and key not in stop:
                        stop[key] = ("slow", row)
                result["rows"].append(row)
                write_outputs(result, args)
    result["total_minutes"] = (time.time() - t_start) / 60
    result["load_average_at_end"] = os.getloadavg()
    write_outputs(result, args)
    log(f"done in {result['total_minutes']:.1f} min: {args.out}")


def projection(slow, prev, n, cap):
    """(projected seconds, message) for size n of a kind whose build ``slow`` took longer than cap;
    the exponent is the kind's fitted one so far (1 without two sizes)."""
    built = [r for r in prev if r.get("status") == "built"]
    b = fit_exponent([r["n"] for r in built], [r["build_seconds"] for r in built])
    b = 1.0 if b is None else b
    proj = slow["build_seconds"] * (n / slow["n"]) ** b
    return proj, (f"skipped: projected too slow: ~{proj:.0f} s at {fmt_n(n)} (N^{b:.2f} from "
                  f"{slow['build_seconds']:.1f} s at {fmt_n(slow['n'])} > --max-build-seconds {cap:g})")


def row_summary(r):
    if r["status"] != "built":
        m = r.get("message", "")
        return m if m.startswith(r["status"]) else f"{r['status']}: {m}"
    s = (f"build {r['build_seconds']:.2f} s, {r['memory_bytes_per_tri']:.1f} B/tri, peak RSS +"
         f"{r['peak_rss_growth_bytes'] / 2**20:.0f} MiB")
    if "mrays" in r:
        s += f", {r['mrays']:.2f} MRay/s, hit {r['hit_rate']:.3f}"
        ag = r.get("agreement")
        if ag:
            s += f", agree {ag['agree_fraction']:.5f}"
    return s


def _py(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


# ---------------------------------------------------------------- outputs

METRICS = [("build_seconds", "build s"), ("memory_bytes_per_tri", "memory B/tri"), ("mrays", "MRay/s")]


def exponents(result):
    out = {}
    for family in {r["family"] for r in result["rows"]}:
        for kind in result["kinds"]:
            rows = [r for r in result["rows"] if r["family"] == family and r["kind"] == kind and r["status"] == "built"]
            e = {m: fit_exponent([r["n"] for r in rows if m in r], [r[m] for r in rows if m in r]) for m, _ in METRICS}
            e["largest_built"] = max((r["n"] for r in rows), default=None)
            out[f"{family}/{kind}"] = e
    return out


def write_outputs(result, args):
    result["exponents"] = exponents(result)
    with open(os.path.join(args.out, "scale.json"), "w") as f:
        json.dump(result, f, indent=1, default=_py)
    png = plot(result, os.path.join(args.out, "scale.png"))
    with open(os.path.join(args.out, "scale.md"), "w") as f:
        f.write(markdown(result, png))


def _g(x, digits=3):
    return "-" if x is None else f"{x:.{digits}g}"


def _b(x):
    return "-" if x is None else f"{x:+.2f}"


def markdown(result, png=None, link=None):
    """The tables from the JSON alone; ``png``: the plot written beside the markdown, ``link``: the
    path the reader sees it under (default: its file name, beside the markdown)."""
    L = [f"# Scaling with scene size\n",
         "```", result["command"], "```\n",
         f"Device {result['device']}, {result['threads']} threads, Warp {result['warp_version']}, library: "
         f"{result['library']}, {result['date']}; MemTotal {result['mem_total'] / GIB:.1f} GiB, MemAvailable at start "
         f"{result['mem_available_at_start'] / GIB:.1f} GiB; load average at start "
         f"{', '.join(f'{x:.2f}' for x in result['load_average_at_start'])}"
         + (f", at end {', '.join(f'{x:.2f}' for x in result['load_average_at_end'])}" if "load_average_at_end" in result else "")
         + (f"; {result['total_minutes']:.1f} min in all." if "total_minutes" in result else " (run in progress)."),
         "",
         "Each row is one build in a fresh process. *build s*: `accel.stats['build_seconds']` (module loading "
         "excluded). *memory B/tri*: `accel.memory_bytes()` / N. *peak RSS growth*: the process's high-water "
         "RSS during the build above its RSS before it (scene already made), in MiB and bytes per triangle. "
         "*tracked peak*: `stats['peak_live_bytes']`, the most bytes the build held at once in the arrays its "
         "budget counts (the scene's included; kinds that allocate through `Accel.alloc`, else '-'). "
         f"*MRay/s*: {result['settings']['rays']:,} primary camera rays (outside view along the box diagonal), all "
         "threads, median of 3 after a warm-up (one trace when it takes over 1 s). *cost/ray*: mean node/cell "
         "visits + triangle tests per ray. *agree*: fraction of rays with the same hit/miss and t "
         "(within 1e-5 x diagonal) as warp_mesh (interval 'exact'), oracle verdicts on up to "
         f"{ORACLE_MAX_RAYS} disagreements up to {fmt_n(ORACLE_MAX_TRIS)} triangles. Kinds with `max_memory_bytes` got "
         f"{result['settings']['budget_fraction']:g} x MemAvailable read just before the build (column *budget GiB*).",
         "",
         "Scenes: *instanced*: a lattice of flattened copies of teapot / birch / bunny / igea / cycloidal (those "
         f"with at most N/2 triangles), each scaled into its cell; *soup*: N random triangles in a unit cube, "
         f"extent {SOUP_SIZE:g}/sqrt(N) (about the same number of triangles crossed per ray at every N).",
         "",
         f"Time cap `--max-build-seconds {result['settings']['max_build_seconds']:g}`: after a kind's build took "
         "longer, its larger sizes are 'skipped: projected too slow' (projection from the kind's fitted exponent), "
         f"but each is still started as a refusal probe and stopped after {result['settings']['probe_seconds']:g} s "
         "of building unless its memory budget refuses it first. brute_force is built at every N and traced up to "
         f"{fmt_n(BRUTE_TRACE_MAX)} triangles, on every k-th ray beyond {BRUTE_TEST_MAX:.0e} ray-triangle tests. "
         "The CPUs are shared with other workers: read the timings with the load averages above.",
         ""]
    if png:
        L += [f"![scaling]({link or os.path.basename(png)})", ""]
    L += ["**Fitted power-law exponents** (least squares of log y on log N over the built sizes >= 100K; "
          "y ~ N^b: build time b ~ 1 is linear, memory/tri b ~ 0 is constant per triangle)", "",
          "| scene | kind | build time b | memory/tri b | MRay/s b | largest N built |", "|---|---|---|---|---|---|"]
    for key, e in sorted(result["exponents"].items()):
        fam, kind = key.split("/")
        L.append(f"| {fam} | {kind} | {_b(e['build_seconds'])} | {_b(e['memory_bytes_per_tri'])} | {_b(e['mrays'])} | "
                 f"{fmt_n(e['largest_built']) if e['largest_built'] else '-'} |")
    L += ["", "**Rows**", "",
          "| scene | N | kind | status | build s | memory B/tri | peak RSS growth MiB (B/tri) | tracked peak MiB | "
          "budget GiB | MRay/s | cost/ray | hit rate | agree | note |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        budget = r.get("params", {}).get("max_memory_bytes")
        bud = f"{budget / GIB:.1f}" if budget else ("none" if r.get("budget_param") is False else "-")
        if r["status"] == "built":
            ag = r.get("agreement")
            if r["kind"] == "warp_mesh":
                agree = "ref"
            elif ag:
                agree = f"{ag['agree_fraction']:.5f}"
                if ag.get("oracle"):
                    o = ag["oracle"]
                    agree += f" (oracle: {o['ours_wrong']} ours / {o['ref_wrong']} ref wrong of {o['judged']})"
            else:
                agree = "-"
            note = r.get("trace", "") if isinstance(r.get("trace"), str) else ""
            if r.get("ray_stride"):
                note = f"every {r['ray_stride']}th ray ({r['rays']:,} rays): O(N) per ray"
            if r.get("note"):
                note = (note + "; " if note else "") + f"started as a refusal probe: {r['note']}"
            if r.get("over_budget"):
                note = (note + "; " if note else "") + "peak RSS growth above the budget"
            L.append(f"| {r['family']} | {fmt_n(r['n'])} | {r['kind']} | built | {r['build_seconds']:.3g} | "
                     f"{r['memory_bytes_per_tri']:.1f} | {r['peak_rss_growth_bytes'] / 2**20:.0f} "
                     f"({r['peak_rss_growth_per_tri']:.0f}) | {_mib(r.get('peak_live_bytes'))} | {bud} | {_g(r.get('mrays'))} | {_g(r.get('mean_cost'))} | "
                     f"{_g(r.get('hit_rate'))} | {agree} | {note} |")
        else:
            msg = r.get("message", "").replace("|", "/").replace("\n", " ")
            extra = ""
            if r["status"] in ("refused", "error"):
                extra = (f" (after {r['seconds_to_refusal']:.2f} s, peak RSS +"
                         f"{r['peak_rss_growth_bytes'] / 2**20:.0f} MiB)")
            if r.get("note"):
                extra += f"; it was started as a refusal probe ({r['note']})"
            L.append(f"| {r['family']} | {fmt_n(r['n'])} | {r['kind']} | {r['status']} | - | - | - | - | {bud} | - | - | - | - | "
                     f"{msg}{extra} |")
    bad = [r for r in result["rows"] if r["status"] in ("crashed", "killed")]
    L += ["", "**Crashes and kills**: " + ("none." if not bad else "")]
    for r in bad:
        L.append(f"- {r['family']} {fmt_n(r['n'])} {r['kind']}: {r['message']}")
    return "\n".join(L) + "\n"


def plot(result, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("matplotlib not installed (pip install -e '.[report]'): no plot")
        return None
    fams = [f for f in FAMILIES if any(r["family"] == f for r in result["rows"])]
    if not fams:
        return None
    fig, axes = plt.subplots(len(fams), 3, figsize=(16, 4.6 * len(fams)), squeeze=False)
    for i, fam in enumerate(fams):
        for j, (m, label) in enumerate(METRICS):
            ax = axes[i][j]
            for kind in result["kinds"]:
                rows = [r for r in result["rows"] if r["family"] == fam and r["kind"] == kind
                        and r["status"] == "built" and r.get(m)]
                if not rows:
                    continue
                b = result["exponents"].get(f"{fam}/{kind}", {}).get(m)
                ax.plot([r["n"] for r in rows], [r[m] for r in rows], "o-",
                        label=f"{kind} (b={b:+.2f})" if b is not None else kind)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("triangles N")
            ax.set_title(f"{fam}: {label}")
            ax.grid(True, which="both", alpha=0.3)
            if ax.lines:
                ax.legend(fontsize=7)
    fig.suptitle(f"warp-accel scaling, {result['device']}, Warp {result['warp_version']}, {result['date'][:10]}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


if __name__ == "__main__":
    main()
