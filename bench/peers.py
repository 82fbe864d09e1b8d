"""Peer libraries as benchmark rows: Embree 4 through the ``embreex`` binding (optional extra ``peers``:
``pip install -e '.[peers]'``). Never a hard dependency: ``embree_status()`` says whether the row can
be measured, and why not.

What the binding offers, and what that means for the figures (embreex 4.x, ``rtcore_scene.pyx``):
- ``EmbreeScene(robust=True)`` sets ``RTC_SCENE_FLAG_ROBUST``; ``TriangleMesh(scene, vertices, faces)``
  copies the mesh in a Python-level loop; the BVH is built (``rtcCommitScene``) on the first ``run``.
  Build time here = the commit (Embree builds on all its TBB threads); the binding's copy is timed
  apart (``copy_seconds``).
- ``run(origins, directions, dists, query, output)``: one ``rtcIntersect1`` / ``rtcOccluded1`` per ray
  in a compiled loop (single rays, no packets), ``tnear = 0``, ``tfar = dists`` (``dists`` is
  overwritten with the hit distances, so every call gets a fresh copy, made before the clock starts).
  ``query='OCCLUDED'`` is a real any-hit query (returns 0 where occluded, -1 where not).
  ``output=1`` returns ``primID``, ``geomID``, ``tfar``, ``u``, ``v``, ``Ng``; Embree's (u, v) weight
  vertices 1 and 2 (p = (1-u-v) v0 + u v1 + v v2), as ours do.
- ``run`` holds the GIL for the whole batch (no ``nogil`` section): Python threads over chunks of a
  batch do not run concurrently (measured: 2 threads are slower than one). The benchmark therefore
  times Embree with one thread only; an all-threads figure needs Embree from C++ (or a binding that
  releases the GIL).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

EMBREE_THREADS_NOTE = ("one thread only: embreex's run() holds the GIL for the whole batch, so no all-threads "
                       "figure (Python threads over chunks ran slower than one)")
EMBREE_TIMING_NOTE = ("timed around embreex's run(): one rtcIntersect1/rtcOccluded1 per ray in the binding's "
                      "compiled loop (no packets), output arrays allocated by the binding")


def embree_status():
    """(available, version or None, note)."""
    try:
        from embreex import mesh_construction, rtcore_scene  # noqa: F401
    except Exception as e:  # ImportError, or a broken native library
        return False, None, f"embreex not importable ({type(e).__name__}: {e}); pip install -e '.[peers]' adds it"
    try:
        from importlib.metadata import version

        ver = version("embreex")
    except Exception:
        ver = None
    return True, ver, EMBREE_TIMING_NOTE


class EmbreeTracer:
    """Embree 4 (embreex) on a warp_accel Scene, traced on the benchmark's RaySets (numpy side)."""

    kind = "embree"

    def __init__(self, scene, robust=True):
        from embreex import mesh_construction, rtcore_scene

        t0 = time.perf_counter()
        self.scene_e = rtcore_scene.EmbreeScene(robust=robust)
        self._mesh = mesh_construction.TriangleMesh(self.scene_e, np.ascontiguousarray(scene.vertices, np.float32),
                                                    np.ascontiguousarray(scene.faces, np.int32))
        t1 = time.perf_counter()
        # the BVH is built (committed) on the first run: one ray with an empty interval
        one = np.zeros((1, 3), np.float32)
        self.scene_e.run(one, one + np.float32(1.0), dists=np.zeros(1, np.float32))
        self.copy_seconds = t1 - t0  # the binding's Python-level copy of the mesh into Embree's buffers
        self.build_seconds = time.perf_counter() - t1  # Embree's BVH build (rtcCommitScene)
        self.robust = robust
        self._last = {}
        self._pool = None

    def prepare(self, rs, threads):
        """Everything that is not tracing (the fresh copies of tfar), done before the clock starts."""
        chunks = np.array_split(np.arange(rs.n), max(1, threads)) if threads > 1 else [np.arange(rs.n)]
        bounds = [(int(c[0]), int(c[-1]) + 1) for c in chunks if len(c)]
        return [(rs.o_np[a:b], rs.d_np[a:b], rs.tmax_np[a:b].copy(), rs.any_hit) for a, b in bounds]

    def trace_prepared(self, rs, parts):
        def one(p):
            o, d, dists, any_hit = p
            if any_hit:
                return self.scene_e.run(o, d, dists=dists, query="OCCLUDED")
            return self.scene_e.run(o, d, dists=dists, output=1)

        if len(parts) == 1:
            res = [one(parts[0])]
        else:
            if self._pool is None or self._pool._max_workers != len(parts):
                self._pool = ThreadPoolExecutor(len(parts))
            res = list(self._pool.map(one, parts))
        self._last[id(rs)] = (rs.any_hit, res)

    def trace(self, rs, threads=1):
        self.trace_prepared(rs, self.prepare(rs, threads))

    def hits(self, rs, make_hits):
        """The last trace of ``rs`` as a Hits (``make_hits(**fields)``), in our conventions: t = +inf and
        prim = -1 on a miss; an occluded any-hit ray reports prim = -2 (hit, face unknown) like
        warp_mesh's, t = 0; no visit/test counters (zeros)."""
        any_hit, res = self._last[id(rs)]
        n = rs.n
        if any_hit:
            occ = np.concatenate(res) == 0 if res else np.zeros(0, bool)
            t = np.where(occ, np.float32(0.0), np.float32(np.inf)).astype(np.float32)
            prim = np.where(occ, -2, -1).astype(np.int32)
            u = np.zeros(n, np.float32)
            v = np.zeros(n, np.float32)
        else:
            cat = {k: np.concatenate([r[k] for r in res]) for k in ("primID", "tfar", "u", "v")}
            prim = cat["primID"].astype(np.int32)
            hit = prim >= 0
            t = np.where(hit, cat["tfar"], np.float32(np.inf)).astype(np.float32)
            u = np.where(hit, cat["u"], 0.0).astype(np.float32)
            v = np.where(hit, cat["v"], 0.0).astype(np.float32)
        zeros = np.zeros(n, np.int32)
        return make_hits(t=t, prim=prim, u=u, v=v, cost=zeros, tests=zeros.copy())

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
