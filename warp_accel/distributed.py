"""Many views and ray batches on a Dask cluster, and one batch split over several Warp devices.

    from dask.distributed import Client
    from warp_accel import distributed as wd

    client = Client("tcp://scheduler:8786")               # or a LocalCluster's client
    views = wd.orbit_views(scene, 1000, 320, 240)         # or [wd.View("cam0", eye, target), ...]
    run = wd.trace_views(client, scene, "bvh", views, out_dir="out/frames", png=True)
    hits, meta = wd.load_result("out/frames/view0000.npz")

    run = wd.trace_batches(client, scene, "bvh", {"lidar0": (o, d), "lidar1": (o, d, 0.0, 50.0)})
    run.results["lidar0"].t                              # in memory when out_dir is None

    accels = wd.build_on_devices(scene, "bvh", ["cuda:0", "cuda:1"])   # one structure per device
    hits = wd.trace_split(accels, o, d)                  # the batch split over them, numpy out

Dask is optional (``pip install 'warp-accel[distributed]'``): it is imported inside the functions that
need it, so ``trace_split`` and ``build_on_devices`` work without it.

How a run works:
- shipping: the scene (or a structure built on the client) goes to every worker once, by
  ``client.scatter(..., broadcast=True)``; a worker that joins or restarts later fetches it from a peer.
- caching: each worker builds the structure once (a pre-build task per worker, or the first task it
  runs) and keeps it in a small per-process cache keyed by a content hash of the scene, kind,
  parameters and devices; later runs on the same scene reuse it.
- tasks: one task per view or batch, at most ``window`` in flight, so neither the client nor the
  scheduler holds millions of futures. With ``out_dir`` every task writes its own ``<id>.npz``
  (and ``<id>.png``) and returns a few numbers; without it, results come back to the client.
- determinism: rays, builds and traces are deterministic and the .npz writer stores no timestamps,
  so a task retried on another worker writes the same bytes.
- failures: Dask reruns the tasks of a worker that died (the nanny restarts it); a task that raised
  is retried ``retries`` times and then the run raises with the view's id; if every worker holding
  the shipment died, it is shipped again. Files are written to a temporary name and renamed, so a
  killed task never leaves a file that counts as done (``fsync=True``: durable across a machine
  crash too).
- resume: a view whose ``<id>.npz`` exists with the same run description (scene hash, kind,
  parameters, view, ...; stored inside the file) is skipped; a file of the same name from another
  run, or one that cannot be read, is an error unless ``on_existing="overwrite"``. Leftover temporary
  files of the run's ids are removed; other files in the directory are ignored (listed in
  ``Run.ignored``). One run per output directory at a time.
"""

from __future__ import annotations

import hashlib
import importlib
import itertools
import json
import math
import os
import re
import sys
import threading
import time
import uuid
import zipfile
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .accel import Accel, Hits
from .scene import Scene

__all__ = ["Run", "View", "build_on_devices", "clear_worker_cache", "load_result", "orbit_views", "scene_key",
           "trace_batches", "trace_split", "trace_views", "worker_stats"]

INSTALL_HINT = "pip install 'warp-accel[distributed]'"
FORMAT = "warp-accel-result/1"
_ID_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$")
_TMP_RE = re.compile(r"^\.(?P<id>[A-Za-z0-9_][A-Za-z0-9_.-]{0,127})\.[0-9a-f]{12}\.tmp\.(npz|png)$")
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed: the same bytes on every write

# final size of the structures in bytes per triangle, measured on the procedural room scenes (36-118),
# doubled for build temporaries and scene-dependent growth; unknown kinds get the largest
_BYTES_PER_TRI = {"warp_mesh": 240, "brute_force": 80, "uniform_grid": 160, "two_level_grid": 120,
                  "irregular_grid": 220, "bvh": 150, "kdtree": 200}
_BYTES_PER_RAY = 128  # rays, intervals, flags, hits and the written copy, per ray in flight


def _require_dask():
    """The dask.distributed module, or an ImportError naming the extra."""
    try:
        return importlib.import_module("distributed")
    except ImportError as e:
        raise ImportError(f"warp_accel.distributed needs Dask's distributed scheduler: {INSTALL_HINT} "
                          f"({type(e).__name__}: {e})") from e


# ---------------------------------------------------------------- views


def _check_id(x, what):
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (str, int, np.integer)):
        raise TypeError(f"{what} id must be a str or an int, got {type(x).__name__} {x!r}")
    s = str(int(x)) if isinstance(x, (int, np.integer)) else x
    if not _ID_RE.match(s):
        raise ValueError(f"{what} id {x!r} is not usable as a file name: 1-128 characters of letters, digits, "
                         f"'_', '.', '-', not starting with '.' or '-'")
    return s


def _vec3(x, name):
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {x!r}")
    return tuple(float(v) for v in a)


@dataclass(frozen=True)
class View:
    """One pinhole camera (``rays.camera_rays``): rows top to bottom, results shaped (height, width).
    ``view_id`` names the output file (``<view_id>.npz``); ints become their decimal string."""

    view_id: str
    eye: tuple
    target: tuple
    up: tuple = (0.0, 1.0, 0.0)
    fov: float = 60.0
    width: int = 320
    height: int = 240

    def __post_init__(self):
        set_ = object.__setattr__  # frozen: normalised values are set once, here
        set_(self, "view_id", _check_id(self.view_id, "view"))
        set_(self, "eye", _vec3(self.eye, f"view {self.view_id}: eye"))
        set_(self, "target", _vec3(self.target, f"view {self.view_id}: target"))
        set_(self, "up", _vec3(self.up, f"view {self.view_id}: up"))
        if self.eye == self.target:
            raise ValueError(f"view {self.view_id}: eye and target coincide")
        if not any(self.up):
            raise ValueError(f"view {self.view_id}: up is zero")
        fov = float(self.fov)
        if not (0.0 < fov < 180.0):
            raise ValueError(f"view {self.view_id}: fov must be in (0, 180) degrees, got {self.fov!r}")
        set_(self, "fov", fov)
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"view {self.view_id}: {name} must be a positive int, got {v!r}")
            set_(self, name, int(v))
        if self.width * self.height >= 2**31:
            raise ValueError(f"view {self.view_id}: {self.width}x{self.height} rays is too many for one task")

    @property
    def rays(self) -> int:
        return self.width * self.height

    def spec(self) -> dict:
        return dict(view_id=self.view_id, eye=list(self.eye), target=list(self.target), up=list(self.up),
                    fov=self.fov, width=self.width, height=self.height)


def orbit_views(scene: Scene, n: int, width: int = 320, height: int = 240, fov: float = 60.0, prefix: str = "view",
                elevation: float = 0.35):
    """n views on a circle around the scene's box centre (y up), at the distance where the bounding
    sphere fits the field of view; ids ``<prefix>0000``, ... Deterministic."""
    from .rays import default_view

    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a warp_accel.Scene, got {type(scene).__name__}")
    n = int(n)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    eye0, target, up = default_view(scene, False, fov=fov, aspect=width / height)
    dist = float(np.linalg.norm(np.asarray(eye0) - target))
    digits = max(4, len(str(max(n - 1, 0))))
    out = []
    for i in range(n):
        a = 2.0 * math.pi * i / max(n, 1)
        off = np.array([math.cos(a), elevation, math.sin(a)])
        eye = np.asarray(target) + dist * off / np.linalg.norm(off)
        out.append(View(f"{prefix}{i:0{digits}d}", tuple(eye), tuple(target), tuple(up), fov, width, height))
    return out


def _check_views(views):
    if isinstance(views, View):
        views = [views]
    views = list(views)
    for i, v in enumerate(views):
        if not isinstance(v, View):
            raise TypeError(f"views[{i}] must be a warp_accel.distributed.View, got {type(v).__name__}")
    _no_duplicates([v.view_id for v in views], "view")
    return views


def _no_duplicates(ids, what):
    seen, dup = set(), []
    for i in ids:
        if i in seen:
            dup.append(i)
        seen.add(i)
    if dup:
        shown = ", ".join(repr(x) for x in sorted(set(dup))[:10])
        raise ValueError(f"duplicate {what} ids (each id names one result): {shown}"
                         f"{' ...' if len(set(dup)) > 10 else ''}")


# ---------------------------------------------------------------- several devices in one process


def _device_names(devices):
    import warp as wp

    if devices is None or isinstance(devices, (str, wp.Device)):
        devices = [devices]
    out = [str(wp.get_device(d)) for d in devices]
    if not out:
        raise ValueError("devices must name at least one Warp device")
    return out


def _clone(accel: Accel, device) -> Accel:
    """The same structure on another device, through its pickle state (bit-identical hits)."""
    state = accel.__getstate__()
    out = object.__new__(type(accel))
    out.__setstate__(state, device)
    return out


def build_on_devices(scene: Scene, kind: str, devices, clone: bool = True, **params) -> list:
    """One structure per entry of ``devices`` (a device may repeat: ["cpu", "cpu"]), for
    ``trace_split``. clone=True builds once on the first device and copies the structure to the
    others (identical structure, so identical hits everywhere); clone=False builds on each."""
    from .accel import build

    names = _device_names(devices)
    first = build(scene, kind, device=names[0], **params)
    return [first] + [_clone(first, d) if clone else build(scene, kind, device=d, **params) for d in names[1:]]


def _host(x, name):
    """numpy view of numpy / wp.array / torch input (no copy where possible)."""
    if hasattr(x, "numpy") and type(x).__module__.split(".")[0] == "warp":
        return x.numpy()
    if type(x).__module__.split(".")[0] == "torch":
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _split_bounds(n, weights):
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"weights must be non-negative finite numbers, not all zero; got {weights!r}")
    edges = np.rint(np.concatenate([[0.0], np.cumsum(w)]) / w.sum() * n).astype(np.int64)
    edges[-1] = n
    return np.maximum.accumulate(edges)


def trace_split(accels, origins, directions, tmin=0.0, tmax=np.inf, any_hit=False, weights=None, threads=None,
                validate=True, fields=None, face_forward=False) -> Hits:
    """Traces one batch split over several structures, one per Warp device (``build_on_devices``): ray
    range k goes to ``accels[k]`` (contiguous ranges sized by ``weights``, default equal), all
    ranges at once from one host thread each. One structure is the same code with one range. Hits
    are numpy arrays of the rays' leading shape, identical to ``accels[0].trace`` on the whole batch.
    ``threads``: CPU threads per CPU structure (default: the cores shared among them)."""
    from .parallel import default_threads

    if isinstance(accels, Accel):
        accels = [accels]
    accels = list(accels)
    if not accels or not all(isinstance(a, Accel) for a in accels):
        raise TypeError("accels must be one warp_accel structure or a non-empty list of them")
    a0 = accels[0]
    for a in accels[1:]:
        if (a.kind, a.scene.num_triangles, a.triangle_test, a.params) != (a0.kind, a0.scene.num_triangles,
                                                                           a0.triangle_test, a0.params):
            raise ValueError(f"trace_split needs the same structure on every device; got {a0!r} and {a!r}")
    o, d = _host(origins, "origins"), _host(directions, "directions")
    if o.ndim < 1 or o.shape[-1] != 3 or d.shape != o.shape:
        raise ValueError(f"origins and directions must both have shape (..., 3), got {o.shape} and {d.shape}")
    shape = o.shape[:-1]
    n = int(np.prod(shape, dtype=np.int64))
    o, d = o.reshape(n, 3), d.reshape(n, 3)
    intervals = []
    for name, x in (("tmin", tmin), ("tmax", tmax)):
        x = _host(x, name)
        if x.ndim and x.shape != shape:
            raise ValueError(f"{name} must be a scalar or have the rays' leading shape {shape}, got {x.shape}")
        intervals.append(x.reshape(n) if x.ndim else x)
    edges = _split_bounds(n, [1.0] * len(accels) if weights is None else weights)
    if len(edges) != len(accels) + 1:
        raise ValueError(f"weights must have one entry per structure ({len(accels)}), got {len(edges) - 1}")
    n_cpu = sum(1 for a in accels if a.device.is_cpu)
    per_cpu = threads if threads is not None else max(1, default_threads() // max(n_cpu, 1))

    def run(k):
        lo, hi = int(edges[k]), int(edges[k + 1])
        t0, t1 = (x[lo:hi] if x.ndim else x for x in intervals)
        try:
            return accels[k].trace(o[lo:hi], d[lo:hi], t0, t1, any_hit=any_hit, threads=per_cpu, validate=validate,
                                   fields=fields, face_forward=face_forward)
        except ValueError as e:
            if len(accels) == 1:
                raise
            raise ValueError(f"{e} (counted within the part traced on {accels[k].device}: rays {lo}..{hi - 1} of "
                             f"the flattened batch; add {lo})") from e

    parts = [k for k in range(len(accels)) if edges[k + 1] > edges[k]] or [0]
    if len(parts) == 1:
        results = [run(parts[0])]
    else:  # Warp releases the GIL in launches: one host thread per device keeps them all busy
        with ThreadPoolExecutor(len(parts), thread_name_prefix="warp-accel-split") as ex:
            results = list(ex.map(run, parts))
    out = {}
    for name in Hits.__dataclass_fields__:
        got = [getattr(r, name) for r in results]
        if got[0] is None:
            continue
        if np.ndim(got[0]) == 0:  # a count over the batch (e.g. capped rays): summed
            out[name] = type(got[0])(sum(got))
            continue
        a = np.concatenate(got) if len(got) > 1 else got[0]
        out[name] = a.reshape(shape + a.shape[1:])
    return Hits(**out)


# ---------------------------------------------------------------- content keys and result files


def scene_key(scene: Scene) -> str:
    """sha256 of the scene's triangles (vertices, faces, mesh ids): equal scenes, equal keys."""
    h = hashlib.sha256()
    for a in (scene.vertices, scene.faces, scene.mesh_ids):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def _json(x) -> str:
    return json.dumps(x, sort_keys=True, separators=(",", ":"), default=repr)


def _ray_digest(o, d, t0, t1) -> str:
    h = hashlib.sha256()
    for a in (o, d, t0, t1):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(memoryview(a).cast("B") if a.ndim else repr(a.item()).encode())
    return h.hexdigest()


def _tmp_name(out_dir, item_id, ext):
    return os.path.join(out_dir, f".{item_id}.{uuid.uuid4().hex[:12]}.tmp.{ext}")


def _write_npz(path, arrays: dict, meta: str, fsync: bool = False):
    """An .npz numpy reads (np.load) with fixed zip timestamps, stored uncompressed: the same
    arrays give the same bytes. Written to a temporary name and renamed (atomic: a killed writer
    leaves only the temporary); fsync=True also survives a machine crash (and costs milliseconds)."""
    tmp = _tmp_name(os.path.dirname(path), os.path.basename(path)[:-4], "npz")
    try:
        with open(tmp, "wb") as fh:
            with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
                for name, a in [("meta", np.array(meta))] + sorted(arrays.items()):
                    info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
                    info.external_attr = 0o644 << 16
                    with zf.open(info, "w", force_zip64=True) as f:
                        np.lib.format.write_array(f, np.asarray(a, order="C"), allow_pickle=False)  # 0-d stays 0-d
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _read_meta(path):
    """The stored run description, or None when the file is not a complete result."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return str(z["meta"][()])
    except Exception:  # a truncated, foreign or damaged file
        return None


def load_result(path):
    """(Hits, meta dict) of a result file written by trace_views / trace_batches."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"][()]))
        arrays = {k: z[k] for k in z.files if k != "meta"}
    return _to_hits(arrays), meta


# ---------------------------------------------------------------- worker side


@dataclass(frozen=True)
class _Shipment:
    """What every worker receives once: a scene to build from, or a built structure."""

    key: str
    kind: str
    params: tuple
    scene: object = None
    accel: object = None


@dataclass(frozen=True)
class _Opts:
    devices: tuple
    out_dir: str | None
    png: bool
    any_hit: bool
    fields: tuple
    face_forward: bool
    tmin: object
    tmax: object
    threads: int | None
    meta: str  # the run description, without the view/batch part
    check_existing: bool
    fsync: bool = False


_CACHE: "OrderedDict[tuple, dict]" = OrderedDict()
_CACHE_LOCK = threading.Lock()
_BUILD_LOCKS: dict = {}
MAX_CACHED = 2  # structures kept per worker process (least recently used dropped)
_COUNTS = {"views": 0, "batches": 0, "reused": 0}
_BUILDS: list = []


def _get_accels(ship: _Shipment, devices):
    """(structures on ``devices``, build seconds or 0.0 when cached) for this worker process."""
    ck = (ship.key, devices)
    with _CACHE_LOCK:
        if ck in _CACHE:
            _CACHE.move_to_end(ck)
            return _CACHE[ck]["accels"], 0.0
        lock = _BUILD_LOCKS.setdefault(ck, threading.Lock())
    with lock:  # one build per key even with several worker threads
        with _CACHE_LOCK:
            if ck in _CACHE:
                return _CACHE[ck]["accels"], 0.0
        t0 = time.perf_counter()
        if ship.accel is not None:
            first = ship.accel if str(ship.accel.device) == devices[0] else _clone(ship.accel, devices[0])
            accels = [first] + [_clone(first, dv) for dv in devices[1:]]
        else:
            accels = build_on_devices(ship.scene, ship.kind, list(devices), **dict(ship.params))
        secs = time.perf_counter() - t0
        with _CACHE_LOCK:
            _CACHE[ck] = {"accels": accels, "seconds": secs}
            while len(_CACHE) > MAX_CACHED:
                _CACHE.popitem(last=False)
            _BUILDS.append({"key": ship.key, "devices": list(devices), "seconds": secs})
        return accels, secs


def _worker_address():
    try:
        from distributed import get_worker

        return get_worker().address
    except Exception:  # run outside a worker (tests of the task functions)
        return None


def _prebuild_task(ship, devices):
    t0 = time.perf_counter()
    accels, secs = _get_accels(ship, devices)
    return {"worker": _worker_address(), "pid": os.getpid(), "build_seconds": secs,
            "seconds": time.perf_counter() - t0, "memory_bytes": int(accels[0].stats.get("memory_bytes", 0))}


def _hits_arrays(hits: Hits, shape):
    lead = np.asarray(hits.t).ndim  # fields beyond the rays' leading dims: (3,) for vectors
    out = {}
    for name in Hits.__dataclass_fields__:
        a = getattr(hits, name)
        if a is not None:
            a = np.asarray(a)
            out[name] = a if a.ndim == 0 else a.reshape(tuple(shape) + a.shape[lead:])  # 0-d: a count
    return out


def _to_hits(arrays) -> Hits:
    """Hits from stored arrays: 0-d ones (counts) become Python numbers; fields this version of
    Hits does not know are dropped."""
    known = Hits.__dataclass_fields__
    return Hits(**{k: (a.item() if np.ndim(a) == 0 else a) for k, a in arrays.items() if k in known})


def _finish(item_id, kind_label, arrays, meta, opts, t_start, times, built, png_fn=None):
    """Writes or returns one task's result; the summary the client gets back."""
    res = {"id": item_id, "status": "traced", "worker": _worker_address(), "pid": os.getpid(), "built": built,
           "rays": int(arrays["t"].size)}
    if opts.out_dir is not None:
        t0 = time.perf_counter()
        if png_fn is not None:  # the picture first: the .npz marks the item done
            png = os.path.join(opts.out_dir, f"{item_id}.png")
            tmp = _tmp_name(opts.out_dir, item_id, "png")
            try:
                png_fn(tmp)
                os.replace(tmp, png)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        path = os.path.join(opts.out_dir, f"{item_id}.npz")
        _write_npz(path, arrays, meta, opts.fsync)
        times["write"] = time.perf_counter() - t0
        res["path"] = path
    else:
        res["arrays"] = arrays
    times["total"] = time.perf_counter() - t_start
    res["seconds"] = times
    with _CACHE_LOCK:
        _COUNTS[kind_label] += 1
    return res


def _already_done(opts, item_id, meta):
    if opts.out_dir is None or not opts.check_existing:
        return False
    path = os.path.join(opts.out_dir, f"{item_id}.npz")
    if not os.path.exists(path) or _read_meta(path) != meta:
        return False
    return not opts.png or os.path.exists(os.path.join(opts.out_dir, f"{item_id}.png"))


def _view_meta(base: str, view: View) -> str:
    return _json({"run": json.loads(base), "view": view.spec()})


def _view_task(ship: _Shipment, view: View, opts: _Opts):
    t_start = time.perf_counter()
    meta = _view_meta(opts.meta, view)
    if _already_done(opts, view.view_id, meta):  # an earlier attempt finished it (rerun after a lost worker)
        with _CACHE_LOCK:
            _COUNTS["reused"] += 1
        return {"id": view.view_id, "status": "exists", "worker": _worker_address(), "pid": os.getpid()}
    from . import rays as R

    accels, built = _get_accels(ship, opts.devices)
    scene = accels[0].scene
    t0 = time.perf_counter()
    o, d = R.camera_rays(scene, view.width, view.height, eye=view.eye, target=view.target, up=view.up,
                         fov=view.fov, device="cpu")  # rays on the host: the same bits whatever the devices
    t1 = time.perf_counter()
    hits = trace_split(accels, o, d, opts.tmin, opts.tmax, any_hit=opts.any_hit, threads=opts.threads,
                       fields=opts.fields, face_forward=opts.face_forward)
    times = {"rays": t1 - t0, "trace": time.perf_counter() - t1}
    arrays = _hits_arrays(hits, (view.height, view.width))

    def png_fn(path):
        from . import picture

        shaded = picture.shade(scene, hits, d, view.width, view.height)
        vmax = float(max(int(hits.cost.max()), 1))
        heat = picture.heat(hits.cost, vmax, view.width, view.height)
        picture.write_png(path, [(f"{view.view_id} {accels[0].kind}", shaded, heat, float(hits.cost.mean()))],
                          view.width, view.height, vmax)

    return _finish(view.view_id, "views", arrays, meta, opts, t_start, times, built,
                   png_fn if opts.png else None)


def _batch_meta(base: str, batch_id, digest, shape) -> str:
    return _json({"run": json.loads(base), "batch": {"id": batch_id, "rays": digest, "shape": list(shape)}})


def _batch_task(ship: _Shipment, batch, opts: _Opts):
    t_start = time.perf_counter()
    batch_id, o, d, t0, t1, digest = batch
    shape = o.shape[:-1]
    meta = _batch_meta(opts.meta, batch_id, digest, shape)
    if _already_done(opts, batch_id, meta):
        with _CACHE_LOCK:
            _COUNTS["reused"] += 1
        return {"id": batch_id, "status": "exists", "worker": _worker_address(), "pid": os.getpid()}
    accels, built = _get_accels(ship, opts.devices)
    ts = time.perf_counter()
    hits = trace_split(accels, o, d, t0, t1, any_hit=opts.any_hit, threads=opts.threads, fields=opts.fields,
                       face_forward=opts.face_forward)
    times = {"trace": time.perf_counter() - ts}
    return _finish(batch_id, "batches", _hits_arrays(hits, shape), meta, opts, t_start, times, built)


def _stats_task():
    with _CACHE_LOCK:
        return {"pid": os.getpid(), "views": _COUNTS["views"], "batches": _COUNTS["batches"],
                "reused": _COUNTS["reused"], "builds": [dict(b) for b in _BUILDS],
                "cached": [{"key": k[0], "devices": list(k[1]), "seconds": v["seconds"]} for k, v in _CACHE.items()]}


def _clear_task():
    with _CACHE_LOCK:
        n = len(_CACHE)
        _CACHE.clear()
        _BUILD_LOCKS.clear()
    return n


def worker_stats(client) -> dict:
    """Per worker address: pid, views and batches traced by this process, results found already
    written ("reused"), its builds (key, devices, seconds) and the structures it caches."""
    _require_dask()
    return client.run(_stats_task)


def clear_worker_cache(client) -> dict:
    """Drops every worker's cached structures; returns how many each dropped."""
    _require_dask()
    return client.run(_clear_task)


# ---------------------------------------------------------------- client side

# evaluated on every worker by client.run: needs nothing importable but the standard library
_PROBE = ("(lambda im: {'warp': im('warp').__version__, 'module': im('warp_accel.distributed').__file__, "
          "'devices': [str(x) for x in im('warp').get_devices()], 'pid': im('os').getpid(), "
          "'python': im('sys').executable})(__import__('importlib').import_module)")


@dataclass
class Run:
    """What a run did. ``results``: id -> Hits (numpy, views shaped (height, width)) when out_dir is
    None; with out_dir, ``path(id)`` is an item's .npz (``out_dir/<id>.npz``). ``traced``: ids
    traced by this run's tasks; ``skipped``: complete in out_dir before the run; ``reused``: found
    written by a rerun task (its first attempt finished before its worker died); ``ignored``: other
    files in out_dir; ``removed``: leftover temporary files deleted. ``seconds``: wall times of
    the phases (check, ship, build, trace, total); ``builds``: per worker, the pre-build's report;
    ``task_seconds``: the traced tasks' own times summed per phase (rays, trace, write, total),
    with their count."""

    results: dict | None = None
    out_dir: str | None = None
    traced: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    reused: list = field(default_factory=list)
    ignored: list = field(default_factory=list)
    removed: list = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    builds: dict = field(default_factory=dict)
    task_seconds: dict = field(default_factory=dict)
    workers: int = 0
    dashboard: str | None = None

    def path(self, item_id) -> str:
        if self.out_dir is None:
            raise ValueError("this run kept its results in memory (no out_dir)")
        return os.path.join(self.out_dir, f"{_check_id(item_id, 'result')}.npz")


def _connect(dd, client, timeout):
    """(a running Client, whether we made it)."""
    if isinstance(client, str):
        t0 = time.perf_counter()
        try:
            c = dd.Client(client, timeout=timeout, set_as_default=False)
        except (OSError, TimeoutError) as e:
            raise ConnectionError(f"cannot reach the Dask scheduler at {client!r} (gave up after "
                                  f"{time.perf_counter() - t0:.1f} s, timeout {timeout} s): {e}") from e
        return c, True
    if not isinstance(client, dd.Client):
        raise TypeError(f"client must be a dask.distributed.Client or a scheduler address, got {type(client).__name__}")
    if getattr(client, "asynchronous", False):
        raise TypeError("an asynchronous Client is not supported; pass a synchronous one")
    status = getattr(client, "status", None)
    if status != "running":
        sched = getattr(client, "scheduler", None)
        addr = getattr(sched, "address", None) or getattr(client, "_start_arg", None)
        raise ConnectionError(f"the Dask client is not connected to its scheduler {addr!r} (status {status!r})")
    return client, False


def _scheduler_info(client):
    """Every worker's entry (newer Dask lists only a few unless asked for all)."""
    try:
        return client.scheduler_info(n_workers=-1)
    except TypeError:  # Dask before the n_workers argument
        return client.scheduler_info()


def _dashboard(client):
    try:  # a cluster object formats a link even without a dashboard: ask the scheduler
        if "dashboard" not in _scheduler_info(client).get("services", {}):
            return None
        return client.dashboard_link
    except Exception:
        return None


def _check_workers(client, devices, timeout):
    """Workers present, each with warp-lang and this module importable and the devices present."""
    import warp as wp

    addr = client.scheduler.address
    try:
        client.wait_for_workers(1, timeout=timeout)
    except (TimeoutError, OSError) as e:
        raise RuntimeError(f"no Dask workers joined the scheduler at {addr} within {timeout} s") from e
    probes = client.run(eval, _PROBE, on_error="return")
    bad, versions = [], {}
    for w, p in sorted(probes.items()):
        if isinstance(p, BaseException):
            name = getattr(p, "name", None)
            what = ("warp-lang (the 'warp' module)" if name == "warp" else
                    f"the '{name}' module" if name else "warp-lang / warp-accel")
            bad.append(f"worker {w} cannot import {what}: {type(p).__name__}: {p}. Every worker needs warp-lang "
                       f"and warp-accel in its environment ({INSTALL_HINT})")
            continue
        versions.setdefault(p["warp"], []).append(w)
        missing = [dv for dv in devices if dv not in p["devices"]]
        if missing:
            bad.append(f"worker {w} has no Warp device {', '.join(missing)} (it has {', '.join(p['devices'])})")
    if bad:
        raise RuntimeError("; ".join(bad))
    if len(versions) > 1:
        raise RuntimeError(f"workers run different warp-lang versions {sorted(versions)} (results would differ "
                           f"between workers): {versions}")
    if versions and wp.config.version not in versions:
        import warnings

        warnings.warn(f"the workers run warp-lang {next(iter(versions))}, this process {wp.config.version}: "
                      f"results may differ from a local trace", RuntimeWarning, stacklevel=3)
    return probes


def _estimate_bytes(ship: _Shipment, n_devices) -> int:
    """Bytes a worker holds for the run's structure: the shipped object, its device copies, the build."""
    if ship.accel is not None:
        a = ship.accel
        return 2 * int(a.stats.get("memory_bytes", 0)) * n_devices + _scene_bytes(a.scene)
    s = ship.scene
    per_tri = _BYTES_PER_TRI.get(ship.kind, max(_BYTES_PER_TRI.values()))
    return _scene_bytes(s) + s.num_triangles * (36 + per_tri * n_devices)


def _scene_bytes(s: Scene) -> int:
    return int(s.vertices.nbytes + s.faces.nbytes + s.mesh_ids.nbytes)


def _check_memory(client, ship, n_devices, rays_per_task):
    import dask

    pause = dask.config.get("distributed.worker.memory.pause", 0.8) or 0.95
    need = _estimate_bytes(ship, n_devices)
    bad = []
    for w, info in sorted(_scheduler_info(client)["workers"].items()):
        limit = info.get("memory_limit") or 0
        if not limit:
            continue  # no limit set
        used = int(info.get("metrics", {}).get("memory", 0))
        task = rays_per_task * _BYTES_PER_RAY * max(int(info.get("nthreads", 1)), 1)
        budget = limit * pause - used
        if need + task > budget:
            bad.append(f"worker {w}: needs about {(need + task) / 2**20:.0f} MiB (scene and structure "
                       f"{need / 2**20:.0f} MiB, tasks in flight {task / 2**20:.0f} MiB) but has "
                       f"{max(budget, 0) / 2**20:.0f} MiB ({pause:.0%} of its memory_limit {limit / 2**20:.0f} MiB "
                       f"less {used / 2**20:.0f} MiB in use)")
    if bad:
        raise MemoryError("the scene is too large for the workers' memory budget: " + "; ".join(bad) +
                          ". Use workers with a larger memory_limit, a smaller scene, or fewer rays per task.")
    return need


def _prepare_ship(scene, kind, params):
    from .accel import kinds as _kinds

    params = dict(params or {})
    if isinstance(scene, Accel):
        if kind not in (None, scene.kind):
            raise ValueError(f"kind {kind!r} given with a built {scene.kind} structure")
        if params:
            raise ValueError("params given with a built structure (its parameters are fixed)")
        kind, params = scene.kind, dict(scene.params, triangle_test=scene.triangle_test)
        src, accel = scene.scene, scene
    elif isinstance(scene, Scene):
        src, accel = scene, None
        if kind not in _kinds():
            raise ValueError(f"unknown structure kind {kind!r}; known: {', '.join(_kinds())}")
        from .accel import _REGISTRY

        known = set(_REGISTRY[kind].defaults()) | {"triangle_test"}
        unknown = sorted(set(params) - known)
        if unknown:
            raise TypeError(f"{kind}: unknown parameters {unknown}; known: {sorted(known)}")
    else:
        raise TypeError(f"scene must be a warp_accel.Scene or a built structure, got {type(scene).__name__}")
    items = tuple(sorted(params.items()))
    skey = scene_key(src)
    key = hashlib.sha256(_json({"scene": skey, "kind": kind, "params": dict(items),
                                "prebuilt": accel is not None}).encode()).hexdigest()
    return _Shipment(key=key, kind=kind, params=items, scene=None if accel is not None else src, accel=accel), skey


def _run_description(skey, ship, devices, any_hit, fields, face_forward, tmin, tmax):
    return _json({"format": FORMAT, "scene": skey, "kind": ship.kind, "params": dict(ship.params),
                  "devices": list(devices), "any_hit": bool(any_hit), "fields": list(fields),
                  "face_forward": bool(face_forward), "tmin": tmin, "tmax": tmax})


def _scan_out_dir(out_dir, metas: dict, png, on_existing):
    """(ids still to do, ids complete, foreign files, removed temporaries) for a resumed run."""
    if on_existing not in ("resume", "overwrite", "error"):
        raise ValueError(f"on_existing must be 'resume', 'overwrite' or 'error', got {on_existing!r}")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise NotADirectoryError(f"out_dir {out_dir!r} exists and is not a directory")
    os.makedirs(out_dir, exist_ok=True)
    names = set(os.listdir(out_dir))
    ours = set()
    for i in metas:
        ours.update((f"{i}.npz", f"{i}.png"))
    removed = []
    for nm in sorted(names):
        m = _TMP_RE.match(nm)
        if m and m.group("id") in metas:  # a task killed while writing
            os.unlink(os.path.join(out_dir, nm))
            removed.append(nm)
    ignored = sorted(nm for nm in names - ours if nm not in removed)
    existing = [i for i in metas if f"{i}.npz" in names]
    if existing and on_existing == "error":
        raise FileExistsError(f"out_dir {out_dir!r} already holds {len(existing)} results of this run's ids "
                              f"(e.g. {existing[0]}.npz); pass on_existing='resume' or 'overwrite'")
    todo, done, wrong, damaged = [], [], [], []
    for i, meta in metas.items():
        if f"{i}.npz" not in names or on_existing == "overwrite":
            todo.append(i)
            continue
        got = _read_meta(os.path.join(out_dir, f"{i}.npz"))
        if got is None:
            damaged.append(i)
        elif got != meta:
            wrong.append((i, _differs(got, meta)))
        elif png and f"{i}.png" not in names:
            todo.append(i)  # the picture is missing: traced again, same .npz bytes
        else:
            done.append(i)
    if damaged or wrong:
        lines = [f"{i}.npz cannot be read as a result (foreign or damaged)" for i in damaged[:5]]
        lines += [f"{i}.npz holds a result of another run ({what} differ)" for i, what in wrong[:5]]
        more = len(damaged) + len(wrong) - len(lines)
        raise ValueError(f"out_dir {out_dir!r}: " + "; ".join(lines) + (f"; and {more} more" if more > 0 else "") +
                         ". Remove those files, use another out_dir, or pass on_existing='overwrite'.")
    return todo, done, ignored, removed


def _differs(a: str, b: str) -> str:
    try:
        x, y = json.loads(a), json.loads(b)
    except ValueError:
        return "descriptions"
    keys = []
    for part in sorted(set(x) | set(y)):
        xa, ya = x.get(part), y.get(part)
        if isinstance(xa, dict) and isinstance(ya, dict):
            keys += [k for k in sorted(set(xa) | set(ya)) if xa.get(k) != ya.get(k)]
        elif xa != ya:
            keys.append(part)
    return ", ".join(keys) or "descriptions"


class _Progress:
    def __init__(self, progress, label, total, skipped, workers, dashboard):
        self.fn = progress if callable(progress) else None
        self.show = progress is True
        self.label, self.total, self.t0, self.last, self.done = label, total, time.perf_counter(), 0.0, 0
        if self.show:
            dash = f"; dashboard {dashboard}" if dashboard else ""
            print(f"warp_accel.distributed: {total} {label}s to trace on {workers} workers ({skipped} already done)"
                  f"{dash}", file=sys.stderr, flush=True)

    def step(self, item_id):
        self.done += 1
        if self.fn is not None:
            self.fn(self.done, self.total, item_id)
        now = time.perf_counter()
        if self.show and (now - self.last > 2.0 or self.done == self.total):
            self.last = now
            rate = self.done / max(now - self.t0, 1e-9)
            print(f"warp_accel.distributed: {self.done}/{self.total} {self.label}s ({rate:.1f}/s)", file=sys.stderr,
                  flush=True)


def _run(client, label, items, ids, metas, task, out_dir, devices, png, on_existing,
         retries, window, progress, prebuild, timeout, rays_per_task, opts_kw):
    dd = _require_dask()
    if not (isinstance(progress, bool) or callable(progress)):
        raise TypeError(f"progress must be True, False or a callable (done, total, id), got {progress!r}")
    for name, v, least in (("retries", retries, 0), ("window", window, 1)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < least):
            raise ValueError(f"{name} must be an int >= {least}, got {v!r}")
    t_start = time.perf_counter()
    run = Run()
    todo_ids = list(ids)
    if out_dir is not None:
        out_dir = os.path.abspath(os.fspath(out_dir))
        todo_ids, done, run.ignored, run.removed = _scan_out_dir(out_dir, metas, png, on_existing)
        run.skipped = done
        run.out_dir = out_dir
    else:
        run.results = {}
    todo = set(todo_ids)
    ship, _ = opts_kw.pop("_ship")
    client, own = _connect(dd, client, timeout)
    futures, ship_fut = {}, None
    try:
        _check_workers(client, devices, timeout)
        _check_memory(client, ship, len(devices), rays_per_task)
        run.dashboard = _dashboard(client)
        run.workers = len(_scheduler_info(client)["workers"])
        run.seconds["check"] = time.perf_counter() - t_start
        if not todo:
            run.seconds["total"] = time.perf_counter() - t_start
            return run
        opts = _Opts(devices=tuple(devices), out_dir=out_dir, png=bool(png),
                     check_existing=on_existing != "overwrite", **opts_kw)
        t0 = time.perf_counter()
        ship_fut = client.scatter(ship, broadcast=True, hash=False)
        run.seconds["ship"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if prebuild:
            workers = list(_scheduler_info(client)["workers"])
            pre = [client.submit(_prebuild_task, ship_fut, tuple(devices), key=f"warp-accel-build-{uuid.uuid4().hex}",
                                 workers=[w], allow_other_workers=True, pure=False) for w in workers]
            for r in client.gather(pre):
                run.builds[r["worker"]] = r
        run.seconds["build"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        prog = _Progress(progress, label, len(todo), len(ids) - len(todo), run.workers, run.dashboard)
        nthreads = sum(client.nthreads().values())
        window = window or max(16, 4 * nthreads)
        pending = (it for it, i in zip(items, ids) if i in todo)
        attempts = {}
        # results fetched by as_completed in the background, not one blocking round trip each
        ac = dd.as_completed(with_results=True, raise_errors=False)
        tag = uuid.uuid4().hex[:12]  # per run: two runs (other out_dir, png) never share a task key

        def submit(item, item_id):
            n = attempts[item_id] = attempts.get(item_id, 0) + 1
            key = f"warp-accel-{label}-{tag}-{item_id}" + (f"-{n}" if n > 1 else "")
            f = client.submit(task, ship_fut, item, opts, key=key, retries=retries, pure=False)
            futures[f.key] = (f, item, item_id)
            ac.add(f)

        for item in itertools.islice(pending, window):
            submit(item, _item_id(item))
        for f, res in ac:
            _, item, item_id = futures.pop(f.key)
            if f.status == "finished" and isinstance(res, dict):
                r, err = res, None
            else:  # the task raised: (type, exception, traceback); or it was cancelled (its input lost)
                r, err = None, res[1] if isinstance(res, tuple) and len(res) == 3 else res
            f.release()
            if r is not None:
                if r["status"] == "exists":
                    run.reused.append(item_id)
                else:
                    run.traced.append(item_id)
                    for k, v in r["seconds"].items():  # sums, not a list: a run may have millions
                        run.task_seconds[k] = run.task_seconds.get(k, 0.0) + v
                    run.task_seconds["count"] = run.task_seconds.get("count", 0) + 1
                    if run.results is not None:
                        run.results[item_id] = _to_hits(r["arrays"])
                prog.step(item_id)
                nxt = next(pending, None)
                if nxt is not None:
                    submit(nxt, _item_id(nxt))
                continue
            if f.status != "error" and attempts[item_id] <= retries:
                # cancelled: every worker holding its input (the shipment) died; ship again, resubmit
                if ship_fut.status != "finished":
                    client.wait_for_workers(1, timeout=timeout)
                    ship_fut = client.scatter(ship, broadcast=True, hash=False)
                submit(item, item_id)
                continue
            raise RuntimeError(f"{label} {item_id!r} failed on the cluster ({attempts[item_id]} submission(s), "
                               f"{retries} retries each): {type(err).__name__}: {err}") from err
        run.seconds["trace"] = time.perf_counter() - t0
        if out_dir is not None:  # temporaries of tasks killed during this run (none is running now)
            for nm in os.listdir(out_dir):
                m = _TMP_RE.match(nm)
                if m and m.group("id") in metas:
                    try:
                        os.unlink(os.path.join(out_dir, nm))
                        run.removed.append(nm)
                    except FileNotFoundError:
                        pass
        run.seconds["total"] = time.perf_counter() - t_start
        return run
    finally:
        for f, _, _ in futures.values():  # interrupted: what is not done yet is dropped (a rerun resumes)
            f.cancel()
        if ship_fut is not None:
            ship_fut.release()
        if own:
            client.close()


def _item_id(item):
    return item.view_id if isinstance(item, View) else item[0]


def _common(scene, kind, params, devices, fields, threads):
    fields = tuple(fields or ())
    from .accel import BASIC_FIELDS, EXTRA_FIELDS

    unknown = [f for f in fields if f not in BASIC_FIELDS + EXTRA_FIELDS]
    if unknown:
        raise ValueError(f"unknown fields {unknown}; known: {list(BASIC_FIELDS + EXTRA_FIELDS)}")
    fields = tuple(f for f in EXTRA_FIELDS if f in fields)
    devices = _device_names_lazy(devices)
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be a positive int or None, got {threads!r}")
    ship, skey = _prepare_ship(scene, kind, params)
    return ship, skey, devices, fields


def _device_names_lazy(devices):
    """Device names as the user wrote them (checked on the workers; "cuda" means "cuda:0")."""
    if devices is None or isinstance(devices, str):
        devices = [devices or "cpu"]
    out = [str(d) for d in devices]
    if not out:
        raise ValueError("devices must name at least one Warp device")
    return ["cuda:0" if d == "cuda" else d for d in out]


def _scalar_interval(x, name):
    v = float(x)
    if math.isnan(v):
        raise ValueError(f"{name} is NaN")
    return v


def trace_views(client, scene, kind=None, views=(), out_dir=None, params=None, *, devices="cpu", any_hit=False,
                fields=None, face_forward=False, tmin=0.0, tmax=math.inf, png=False, threads=1,
                on_existing="resume", retries=2, window=None, progress=True, prebuild=True, timeout=10.0,
                fsync=False) -> Run:
    """Traces every View on the cluster of ``client`` (a Client or a scheduler address). ``scene``: a
    Scene (each worker builds ``kind`` with ``params`` once) or a built structure (shipped as it is).
    ``out_dir``: one ``<view_id>.npz`` per view (np.load / load_result: t, prim, u, v, cost, tests and
    ``fields``, shaped (height, width), plus the run description "meta") and, with png=True, a
    shaded picture with its cost heatmap; the client holds no results. Without out_dir the
    results come back in ``Run.results``. ``devices``: Warp devices each task splits its rays over
    (one structure per device per worker). ``threads``: CPU threads per task (1: the worker's
    threads are the parallelism). ``on_existing``: "resume" (skip complete results of the same
    run; raise on others), "overwrite" or "error". ``progress``: True prints a line with the
    dashboard link and the rate to stderr, a callable gets (done, total, id), False is silent.
    ``retries``: reruns of a task that raised (a task of a worker that died is rerun by Dask anyway).
    ``window``: tasks in flight (default 4 per worker thread, at least 16). ``prebuild``: build on
    every worker before the first view (else on first use). ``timeout``: seconds to reach the
    scheduler and to wait for a first worker. ``fsync``: make every file durable before renaming it."""
    views = _check_views(views)
    ship, skey, devices, fields = _common(scene, kind, params, devices, fields, threads)
    t0, t1 = _scalar_interval(tmin, "tmin"), _scalar_interval(tmax, "tmax")
    if t0 > t1:
        raise ValueError(f"tmin > tmax ({t0} > {t1})")
    base = _run_description(skey, ship, devices, any_hit, fields, face_forward, t0, t1)
    metas = {v.view_id: _view_meta(base, v) for v in views}
    rays_per_task = max((v.rays for v in views), default=0)
    return _run(client, "view", views, [v.view_id for v in views], metas, _view_task, out_dir,
                devices, png, on_existing, retries, window, progress, prebuild, timeout, rays_per_task,
                dict(_ship=(ship, skey), any_hit=bool(any_hit), fields=fields, face_forward=bool(face_forward),
                     tmin=t0, tmax=t1, threads=threads, meta=base, fsync=bool(fsync)))


def _check_batches(ray_batches):
    """[(id, origins, directions, tmin, tmax, digest)] with float32 rays (what trace converts to)."""
    if isinstance(ray_batches, dict):
        pairs = list(ray_batches.items())
    else:
        pairs = list(enumerate(ray_batches))
    ids = [_check_id(k, "batch") for k, _ in pairs]
    _no_duplicates(ids, "batch")
    out = []
    for bid, (_, b) in zip(ids, pairs):
        if not isinstance(b, (tuple, list)) or len(b) not in (2, 4):
            raise ValueError(f"batch {bid}: expected (origins, directions) or (origins, directions, tmin, tmax)")
        o, d = (np.asarray(_host(x, n)) for x, n in zip(b[:2], ("origins", "directions")))
        for name, x in (("origins", o), ("directions", d)):
            if x.dtype.kind != "f":
                raise TypeError(f"batch {bid}: {name} must be floating point, got dtype {x.dtype}")
            if x.ndim < 1 or x.shape[-1] != 3:
                raise ValueError(f"batch {bid}: {name} must have shape (..., 3), got {x.shape}")
        if o.shape != d.shape:
            raise ValueError(f"batch {bid}: origins and directions have different shapes {o.shape} and {d.shape}")
        o = np.ascontiguousarray(o, dtype=np.float32)
        d = np.ascontiguousarray(d, dtype=np.float32)
        ts = []
        for name, x in zip(("tmin", "tmax"), b[2:] if len(b) == 4 else (0.0, math.inf)):
            a = np.asarray(_host(x, name))
            if a.dtype.kind not in "fiu":
                raise TypeError(f"batch {bid}: {name} must be numbers, got dtype {a.dtype}")
            if a.ndim and a.shape != o.shape[:-1]:
                raise ValueError(f"batch {bid}: {name} must be a scalar or have the rays' leading shape "
                                 f"{o.shape[:-1]}, got {a.shape}")
            ts.append(np.ascontiguousarray(a, dtype=np.float32) if a.ndim else np.float32(a))
        out.append((bid, o, d, ts[0], ts[1], _ray_digest(o, d, ts[0], ts[1])))
    return out


def trace_batches(client, scene, kind=None, ray_batches=(), out_dir=None, params=None, *, devices="cpu",
                  any_hit=False, fields=None, face_forward=False, threads=1, on_existing="resume", retries=2,
                  window=None, progress=True, prebuild=True, timeout=10.0, fsync=False) -> Run:
    """Traces ray batches on the cluster: ``ray_batches`` is a dict id -> batch or a sequence of
    batches (ids 0, 1, ...); a batch is (origins, directions) or (origins, directions, tmin, tmax),
    numpy (..., 3) (converted to float32 as ``trace`` does) with scalar or per-ray intervals. Each
    batch travels with its task (so a rerun elsewhere has it). Results: ``<id>.npz`` per batch in
    ``out_dir`` (the rays' leading shape; the run description includes a hash of the rays, so a
    changed batch is not mistaken for done), else ``Run.results``. Other arguments: trace_views."""
    batches = _check_batches(ray_batches)
    ship, skey, devices, fields = _common(scene, kind, params, devices, fields, threads)
    base = _run_description(skey, ship, devices, any_hit, fields, face_forward, None, None)
    metas = {b[0]: _batch_meta(base, b[0], b[5], b[1].shape[:-1]) for b in batches}
    rays_per_task = max((int(np.prod(b[1].shape[:-1])) for b in batches), default=0)
    return _run(client, "batch", batches, [b[0] for b in batches], metas, _batch_task, out_dir,
                devices, False, on_existing, retries, window, progress, prebuild, timeout, rays_per_task,
                dict(_ship=(ship, skey), any_hit=bool(any_hit), fields=fields, face_forward=bool(face_forward),
                     tmin=None, tmax=None, threads=threads, meta=base, fsync=bool(fsync)))
