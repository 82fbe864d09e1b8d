"""Ray packets on a built BVH: rays on an (H, W) grid (camera rays, or the shadow rays of their
hits) traced in ph x pw tiles, one Warp thread per tile, with one shared near-to-far traversal of
the 4-wide tree (kernels/packets.py explains the algorithm and why the results are exact).

    import warp_accel as wa
    from warp_accel.packets import trace_packets
    accel = wa.build(scene, "bvh")
    o, d = wa.rays.camera_rays(scene, 320, 240)
    hits = trace_packets(accel, o.reshape(240, 320, 3), d.reshape(240, 320, 3), packet=(4, 4))
    # hits.t, hits.prim, ... shaped (240, 320), as accel.trace gives them; hits.fetches: wide nodes
    # the ray's packet visited (shared), hits.visits: box tests of the ray (ray_box4, 4 boxes each)

Results: the closest hit's t is bit for bit the per-ray BVH's (``accel.trace``), any-hit gives the
same hit / miss decision; prim (and u, v) may differ only between triangles hit at the same t (the
triangle test keeps the first tested of equal t, and the order differs). Input kinds and
validation as ``accel.trace`` (numpy or wp.array; ValueError naming the first invalid ray).
``packet``: (rows, columns) of a tile, at most 16 rays; (2, 2) and (4, 4) are the packet sizes,
(1, 1) runs the same code one ray per thread (the overhead of the packet code alone).
``ia=False`` turns off the interval-arithmetic cull of whole packets (each ray asked instead)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from . import parallel
from .accel import Hits, _Rays, hit_arrays, new_bad_ray_record, note_capped, raise_for_bad_rays, ray_batch

PACKET_MAX = 16


@dataclass
class PacketHits(Hits):
    """Hits plus fetches: the wide nodes the ray's packet visited (one traversal for the packet)."""

    fetches: np.ndarray = None


def _kernels():
    from .kernels import packets as PK

    return PK


def check_packet(packet) -> tuple:
    try:
        ph, pw = (int(x) for x in packet)
    except (TypeError, ValueError):
        raise TypeError(f"packet must be (rows, columns), got {packet!r}") from None
    if (ph, pw) != tuple(packet) or ph < 1 or pw < 1 or ph * pw > PACKET_MAX:
        raise ValueError(f"packet must be (rows, columns) of positive ints with at most {PACKET_MAX} rays, "
                         f"got {packet!r}")
    return ph, pw


def check_accel(accel, what="ray packets"):
    """The BVH build whose 4-wide tree ``what`` walks."""
    from .bvh import BvhAccel

    if not isinstance(accel, BvhAccel):
        raise TypeError(f"{what} need(s) a 'bvh' structure (warp_accel.build(scene, 'bvh')), got "
                        f"{getattr(accel, 'kind', type(accel).__name__)!r}")
    if not accel.keeps_wide() or accel.handle.num_wnodes == 0:
        raise ValueError(f"{what} walk(s) the 4-wide tree: build the bvh with the default traversal (wide4)")


def trace_packets(accel, origins, directions, tmin=0.0, tmax=np.inf, packet=(2, 2), any_hit=False, threads=None,
                  validate=True, ia=True) -> PacketHits:
    """Traces the (H, W) grid of rays ``origins``/``directions`` (H, W, 3) in packets of ``packet``
    pixels; tmin/tmax scalars or (H, W). Returns PacketHits shaped (H, W) in the input's kind."""
    check_accel(accel)
    ph, pw = check_packet(packet)
    rays = _Rays(origins, directions, tmin, tmax, accel.device)
    if len(rays.shape) != 2:
        raise ValueError(f"ray packets trace an (H, W) grid of rays: origins must have shape (H, W, 3), got "
                         f"{rays.shape + (3,)}")
    dev, n = accel.device, rays.n
    out = {k: wp.empty(n, dtype=float if k in ("t", "u", "v") else int, device=dev)
           for k in ("t", "prim", "u", "v", "cost", "tests", "fetches")}
    bad = new_bad_ray_record(dev) if validate else None
    capped = trace_packets_device(accel, rays.o, rays.d, rays.t0, rays.t1, rays.shape, (ph, pw), any_hit, out,
                                  threads=threads, flags=bad, ia=ia)
    if validate and n:
        raise_for_bad_rays(bad, rays)
    # wrap() makes Hits of the basic fields; fetches travels in the t slot of a second call
    fetches = out.pop("fetches")
    hits = rays.wrap(out)
    hits = PacketHits(**vars(hits), fetches=rays.wrap(dict.fromkeys(("t", "prim", "u", "v", "cost"), fetches)).t)
    hits.capped = capped
    return hits


def trace_packets_device(accel, o, d, t0, t1, shape, packet, any_hit, out, threads=None, flags=None, ia=True):
    """Traces rays already on the device (flat wp.arrays of the row-major (H, W) grid ``shape``) into
    ``out`` (t, prim, u, v, cost, tests, fetches arrays). No validation or copies (what the benchmark
    times, as Accel.trace_device). Returns the number of rays that reached a step cap."""
    PK = _kernels()
    ph, pw = packet
    height, width = shape
    dev = accel.device
    validate = 0 if flags is None else 1
    if flags is None:
        flags = new_bad_ray_record(dev)
    rays = ray_batch(o, d, t0, t1, dev)
    hits = hit_arrays(out)
    npk = (-(-height // ph)) * (-(-width // pw))
    block = int(PK.BLOCK)
    handle = accel.handle

    def launch(first, stride, count):
        wp.launch(PK.trace_packets_kernel, count * block,
                  [handle, rays, height, width, ph, pw, 1 if any_hit else 0, 1 if ia else 0, first, stride, hits,
                   out["fetches"], validate, flags], device=dev)

    parallel.run_interleaved(launch, -(-npk // block), threads if dev.is_cpu else 1)
    wp.synchronize_device(dev)
    return note_capped(accel, flags)
