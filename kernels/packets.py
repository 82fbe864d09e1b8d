"""Ray packets on the 4-wide BVH: one Warp thread traces a coherent packet of up to 16 camera rays
(2x2 or 4x4 pixels) with one shared traversal (Wald, Boulos, Shirley 2007, "Ray tracing deformable
scenes using dynamic bounding volume hierarchies": first-active-ray descent plus an interval
arithmetic cull of the whole packet).

The traversal walks the BVH handle's wide nodes (kernels/bvh.py Bvh4Node) near to far, as
traverse_wide4 does, but for the packet:
- a child is visited if any active ray of the packet hits its box (ray_box4: bit for bit ray_box);
  each visit carries ``first``, the index of the first ray that hit the box: rays before it missed
  this box or an ancestor's (with a larger or equal interval end), so they are never tested below;
- before the rays are asked, the packet's interval bounds (origins, reciprocals, intervals: every
  ray's rounded slab values lie inside them, see ia_box4) reject the children that no ray can hit,
  with one 4-lane test instead of one per ray; it is used only where every ray of the packet has
  the same finite reciprocal sign per axis (else each ray decides);
- a popped entry is (parent node, lane, first): its box is tested again with the rays' current
  closest hits, from ``first`` on (the packet analogue of traverse_wide4 dropping entries that start
  beyond the best hit); a leaf tests each ray's box first, then the triangles through test_prim;
- per-ray hit records (t, prim, u, v, tests); any-hit retires a ray at its first hit and the packet
  ends when no ray is left.
Every triangle a ray's own traversal would test with a closer-than-final interval is tested here
too (the boxes are the same and every cull is conservative), so closest hits have the same t as the
per-ray BVH and any-hit the same hit / miss decision; the prim of equal-t ties may differ (the test
order differs: test_prim keeps the first of equal t).

Per-ray state is held in fixed local vectors/matrices of PACKET_MAX = 16 rows (no local arrays of
structs in Warp); Ray records are rebuilt from them in one place (packet_ray)."""

import warp as wp

from .bvh import WIDE_STACK_SIZE, BvhHandle, Bvh4Node, WStackI, bvh_ray, finish, ray_box4, sort4_desc
from .geometry import (INF, SLAB_PAD, Hit, HitArrays, Ray, RayBatch, direction_scale, empty_hit, ray_box,
                       ray_interval, ray_valid, record_bad_ray, store_hit, test_prim)

# fuse_fp off as in the trace kernel (accel.make_trace_kernel): the same box and triangle values bit for bit
wp.set_module_options({"enable_backward": False, "fuse_fp": False})

PACKET_MAX = wp.constant(16)
BLOCK = wp.constant(64)  # packets per interleaved block (as the trace kernel's INTERLEAVE_BLOCK rays)
RowsF3 = wp.types.matrix(shape=(16, 3), dtype=wp.float32)
VecF16 = wp.types.vector(length=16, dtype=wp.float32)
VecI16 = wp.types.vector(length=16, dtype=wp.int32)

# traversal steps: what the one per-ray loop of traverse_packet does with a node
STEP_VISIT = wp.constant(0)  # find, per child lane, the first ray that hits it
STEP_RETEST = wp.constant(1)  # a popped interior child: does any ray from first still hit it?
STEP_LEAF = wp.constant(2)  # a leaf child: each ray from first that hits its box tests its triangles


@wp.func
def packet_ray(o: wp.vec3, d: wp.vec3, inv: wp.vec3, olo: wp.vec3, ohi: wp.vec3, shear: wp.vec3, axes: int) -> Ray:
    """A Ray record from the stored fields of one packet row (what bvh_ray computed for it)."""
    r = Ray()
    r.o = o
    r.d = d
    r.inv_d = inv  # not read by ray_box4 or the triangle tests
    r.inv_box = inv
    r.o_lo = olo
    r.o_hi = ohi
    r.kx = axes & 3
    r.ky = (axes >> 2) & 3
    r.kz = (axes >> 4) & 3
    r.sx = shear[0]
    r.sy = shear[1]
    r.sz = shear[2]
    return r


@wp.func
def corner_bounds(a0: wp.vec4, a1: wp.vec4, i0: float, i1: float):
    """Lane-wise (min, max) of the four products a * i for a in [a0, a1], i in [i0, i1] (float32,
    rounded: rounding is monotone, so every rounded a * i with a, i inside lies between them)."""
    lo = wp.vec4()
    hi = wp.vec4()
    for k in range(4):
        p = a0[k] * i0
        q = a0[k] * i1
        r = a1[k] * i0
        s = a1[k] * i1
        lo[k] = wp.min(wp.min(p, q), wp.min(r, s))
        hi[k] = wp.max(wp.max(p, q), wp.max(r, s))
    return lo, hi


@wp.func
def ia_axis(lo: wp.vec4, hi: wp.vec4, olo0: float, olo1: float, ohi0: float, ohi1: float, i0: float, i1: float,
            t0: wp.vec4, t1: wp.vec4):
    """One axis of ia_box4. Every ray of the packet has inv in [i0, i1] (one sign, finite),
    o_lo in [olo0, olo1], o_hi in [ohi0, ohi1]; a ray's rounded lo - o_lo lies in
    [lo - olo1, lo - olo0] (rounded, monotone), and so on."""
    n0 = t0
    n1 = t1
    la, lb = corner_bounds(lo - wp.vec4(olo1), lo - wp.vec4(olo0), i0, i1)
    ha, hb = corner_bounds(hi - wp.vec4(ohi1), hi - wp.vec4(ohi0), i0, i1)
    for k in range(4):
        if i0 >= 0.0:  # near = (lo - o_lo) * inv, far = (hi - o_hi) * inv (slab4)
            n0[k] = wp.max(n0[k], la[k])
            n1[k] = wp.min(n1[k], hb[k])
        else:  # near = (hi - o_hi) * inv, far = (lo - o_lo) * inv
            n0[k] = wp.max(n0[k], ha[k])
            n1[k] = wp.min(n1[k], lb[k])
    return n0, n1


@wp.func
def ia_box4(node: Bvh4Node, imin: wp.vec3, imax: wp.vec3, olo_min: wp.vec3, olo_max: wp.vec3, ohi_min: wp.vec3,
            ohi_max: wp.vec3, tmin: float, tmax: float) -> wp.vec4i:
    """1 per child lane that some ray of the packet may hit, 0 where none can: ray_box4 gives ray r
    t0_r = max(tmin_r, near) >= max(tmin, near lower bounds) and t1_r = min(tmax_r, far) * SLAB_PAD
    <= min(tmax, far upper bounds) * SLAB_PAD (tmin, tmax: the packet's smallest tmin, largest
    current interval end), so a lane whose bounds are empty is empty for every ray. NaN keeps a lane."""
    t0 = wp.vec4(tmin)
    t1 = wp.vec4(tmax)
    x0, x1 = ia_axis(node.lo_x, node.hi_x, olo_min[0], olo_max[0], ohi_min[0], ohi_max[0], imin[0], imax[0], t0, t1)
    y0, y1 = ia_axis(node.lo_y, node.hi_y, olo_min[1], olo_max[1], ohi_min[1], ohi_max[1], imin[1], imax[1], x0, x1)
    z0, z1 = ia_axis(node.lo_z, node.hi_z, olo_min[2], olo_max[2], ohi_min[2], ohi_max[2], imin[2], imax[2], y0, y1)
    out = wp.vec4i()
    for k in range(4):
        out[k] = wp.where(z0[k] > z1[k] * SLAB_PAD, 0, 1)
    return out


@wp.func
def packet_index(tid: int, first: int, stride: int) -> int:
    """Packet of thread tid in the interleaved blocks of one host thread's launch (as trace_kernel)."""
    return ((tid // BLOCK) * stride + first) * BLOCK + tid % BLOCK


@wp.kernel
def trace_packets_kernel(
    h: BvhHandle,
    rays: RayBatch,
    height: int,
    width: int,
    ph: int,
    pw: int,
    any_hit: int,
    use_ia: int,
    first: int,
    stride: int,
    out: HitArrays,
    out_fetch: wp.array(dtype=int),
    validate: int,
    bad: wp.array(dtype=int),
):
    """Packet p (ph x pw pixels of the height x width grid, row-major rays) traced together. Results
    per ray as the trace kernel writes them (cost = box tests + triangle tests); out_fetch: wide nodes the packet visited (shared by its rays)."""
    p = packet_index(wp.tid(), first, stride)
    pcols = (width + pw - 1) // pw
    npk = ((height + ph - 1) // ph) * pcols
    if p >= npk:
        return
    y0 = (p // pcols) * ph
    x0 = (p % pcols) * pw
    n = ph * pw

    ro = RowsF3()
    rd = RowsF3()
    rinv = RowsF3()
    rlo = RowsF3()
    rhi = RowsF3()
    rsh = RowsF3()
    raxes = VecI16()
    ridx = VecI16()
    rtmin = VecF16()
    rbest = VecF16()
    rscale = VecF16()
    ru = VecF16()
    rv = VecF16()
    rprim = VecI16()
    rtests = VecI16()
    rboxes = VecI16()
    ractive = VecI16()
    nactive = int(0)
    # the packet's interval bounds (over its valid rays), and whether every axis has one finite sign
    imin = wp.vec3(INF)
    imax = wp.vec3(-INF)
    olo_min = wp.vec3(INF)
    olo_max = wp.vec3(-INF)
    ohi_min = wp.vec3(INF)
    ohi_max = wp.vec3(-INF)
    tmin_all = float(INF)
    ia_ok = use_ia
    for r in range(n):
        yy = y0 + r // pw
        xx = x0 + r % pw
        ridx[r] = -1
        ractive[r] = 0
        rprim[r] = -1
        rtests[r] = 0
        rboxes[r] = 0
        ru[r] = 0.0
        rv[r] = 0.0
        rscale[r] = 1.0
        rbest[r] = INF
        rtmin[r] = 0.0
        if yy < height and xx < width:
            i = yy * width + xx
            ridx[r] = i
            t = ray_interval(rays, i)
            if validate != 0:
                record_bad_ray(rays.origins[i], rays.directions[i], t[0], t[1], i, bad)
            # the trace kernel's exact power-of-two rescale (identical rays for the traversal)
            s = direction_scale(rays.directions[i])
            d = rays.directions[i] * s
            tmin = t[0] / s
            tmax = t[1] / s
            ray = bvh_ray(h, rays.origins[i], d)
            rscale[r] = s
            if ray_valid(ray) and tmin < tmax:  # an empty interval (e.g. tmin = tmax = 0) never hits
                ractive[r] = 1
                nactive += 1
                ro[r] = ray.o
                rd[r] = ray.d
                rinv[r] = ray.inv_box
                rlo[r] = ray.o_lo
                rhi[r] = ray.o_hi
                rsh[r] = wp.vec3(ray.sx, ray.sy, ray.sz)
                raxes[r] = ray.kx | (ray.ky << 2) | (ray.kz << 4)
                rtmin[r] = tmin
                rbest[r] = tmax
                tmin_all = wp.min(tmin_all, tmin)
                for k in range(3):
                    iv = ray.inv_box[k]
                    if not (wp.abs(iv) < INF):
                        ia_ok = 0
                    imin[k] = wp.min(imin[k], iv)
                    imax[k] = wp.max(imax[k], iv)
                    olo_min[k] = wp.min(olo_min[k], ray.o_lo[k])
                    olo_max[k] = wp.max(olo_max[k], ray.o_lo[k])
                    ohi_min[k] = wp.min(ohi_min[k], ray.o_hi[k])
                    ohi_max[k] = wp.max(ohi_max[k], ray.o_hi[k])
    for k in range(3):
        if imin[k] < 0.0 and imax[k] >= 0.0:
            ia_ok = 0  # mixed signs on an axis: near and far faces differ between rays

    fetches = int(0)
    capped = int(0)
    cur_first = int(-1)
    if h.num_wnodes > 0:
        # the root box: the first ray that hits it starts the walk (rays before it miss the scene)
        for r in range(n):
            if cur_first < 0 and ractive[r] != 0:
                ray = packet_ray(ro[r], rd[r], rinv[r], rlo[r], rhi[r], rsh[r], raxes[r])
                rb = ray_box(ray, h.root_lo, h.root_hi, rtmin[r], rbest[r])
                if rb[0] <= rb[1]:
                    cur_first = r
    if cur_first >= 0:
        tmax_all = float(-INF)
        for r in range(n):
            if ractive[r] != 0:
                tmax_all = wp.max(tmax_all, rbest[r])
        st_e = WStackI()
        st_f = WStackI()
        sp = int(0)
        w = int(0)  # the node whose lanes the step reads
        lane = int(0)  # RETEST / LEAF: the child lane of w
        step = STEP_VISIT
        ninf = float(-INF)
        steps = int(0)
        max_steps = 4 * h.num_wnodes + 4
        while True:
            steps += 1
            if steps > max_steps:
                capped = 1  # each node is visited once, each entry popped once: never expected
                break
            node = h.wnodes[w]
            lane_first = wp.vec4i(-1)
            lane_t = wp.vec4(INF)
            want = wp.vec4i(0)
            if step == STEP_VISIT:
                fetches += 1
                want = wp.vec4i(1)
                if ia_ok != 0:
                    want = ia_box4(node, imin, imax, olo_min, olo_max, ohi_min, ohi_max, tmin_all, tmax_all)
            elif step == STEP_RETEST:
                want[lane] = 1
            need = want[0] + want[1] + want[2] + want[3]
            for r in range(cur_first, n):
                if step != STEP_LEAF and need == 0:
                    break
                if ractive[r] == 0:
                    continue
                ray = packet_ray(ro[r], rd[r], rinv[r], rlo[r], rhi[r], rsh[r], raxes[r])
                b0, b1 = ray_box4(ray, node, rtmin[r], rbest[r])
                rboxes[r] += 1
                for k in range(4):
                    if want[k] != 0 and lane_first[k] < 0 and b0[k] <= b1[k]:
                        lane_first[k] = r
                        lane_t[k] = b0[k]
                        need -= 1
                if step == STEP_LEAF and b0[lane] <= b1[lane]:
                    v = -1 - node.ref[lane]
                    j0 = v >> h.leaf_bits
                    best = empty_hit()
                    best.t = rbest[r]
                    best.prim = rprim[r]
                    best.u = ru[r]
                    best.v = rv[r]
                    for j in range(j0, j0 + (v & ((1 << h.leaf_bits) - 1)) + 1):
                        best = test_prim(h.tris, ray, j, rtmin[r], best)
                        if any_hit != 0 and best.prim >= 0:
                            break
                    rtests[r] += best.tests
                    rbest[r] = best.t
                    rprim[r] = best.prim
                    ru[r] = best.u
                    rv[r] = best.v
                    if any_hit != 0 and best.prim >= 0:
                        ractive[r] = 0
                        nactive -= 1
            nxt = int(-1)
            if step == STEP_LEAF:
                if nactive == 0:
                    break
                tmax_all = float(-INF)
                for r in range(n):
                    if ractive[r] != 0:
                        tmax_all = wp.max(tmax_all, rbest[r])
            elif step == STEP_RETEST:
                if lane_first[lane] >= 0:
                    cur_first = lane_first[lane]
                    w = node.ref[lane]
                    step = STEP_VISIT
                    nxt = 1
            else:
                # hit lanes near to far by their first ray's entry t (missed lanes keyed -inf sort last)
                a0, k0, a1, k1, a2, k2, a3, k3 = sort4_desc(
                    wp.where(lane_first[0] >= 0, lane_t[0], ninf), 0, wp.where(lane_first[1] >= 0, lane_t[1], ninf), 1,
                    wp.where(lane_first[2] >= 0, lane_t[2], ninf), 2, wp.where(lane_first[3] >= 0, lane_t[3], ninf), 3)
                order = wp.vec4i(k0, k1, k2, k3)
                nh = int(0)
                for k in range(4):
                    if lane_first[k] >= 0:
                        nh += 1
                if nh > 0:
                    # farthest first onto the stack, the nearest is the next step
                    for q in range(nh - 1):
                        if sp >= WIDE_STACK_SIZE:
                            capped = 1  # the collapse bounds the stack (sah_children): never expected
                        else:
                            st_e[sp] = (w << 2) | order[q]
                            st_f[sp] = lane_first[order[q]]
                            sp += 1
                    kk = order[nh - 1]
                    cur_first = lane_first[kk]
                    if node.ref[kk] >= 0:
                        w = node.ref[kk]
                        step = STEP_VISIT
                    else:
                        lane = kk
                        step = STEP_LEAF
                    nxt = 1
            if nxt < 0:
                if sp == 0:
                    break
                sp -= 1
                w = st_e[sp] >> 2
                lane = st_e[sp] & 3
                cur_first = st_f[sp]
                if h.wnodes[w].ref[lane] >= 0:
                    step = STEP_RETEST
                else:
                    step = STEP_LEAF
    if capped != 0:
        wp.atomic_add(bad, 3, 1)
    for r in range(n):
        i = ridx[r]
        if i >= 0:
            best = empty_hit()
            if ractive[r] != 0 or rprim[r] >= 0:
                best.t = rbest[r]
                best.prim = rprim[r]
                best.u = ru[r]
                best.v = rv[r]
                best = finish(h, best)
            store_hit(out, i, best.t * rscale[r], best.prim, best.u, best.v, rboxes[r], rtests[r])
            out_fetch[i] = fetches
