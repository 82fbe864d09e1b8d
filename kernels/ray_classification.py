"""5D ray classification (Arvo & Kirk 1987, "Fast ray tracing by ray classification") for one batch
of rays on a built BVH: each ray is a 5D point (direction cube face, its (u, v) on the face, its
3D origin), the batch is grouped into 5D cells, every occupied cell gets the candidate triangles of
its beam, and each ray tests only its cell's candidates.

Cells: face f = 2 k + (d_k < 0) for the dominant axis k of d (geometry.dominant_axis, make_ray's kz), (u, v) =
(d_i, d_j) / |d_k| (i = (k + 1) % 3, j = (k + 2) % 3, both in [-1, 1]) in a D x D grid on the face,
the origin in an R^3 grid over the BVH's root box (origins outside clamp to a boundary cell). The
key only groups rays; nothing below relies on a ray lying inside its nominal cell.

Beam of a cell: the box of its rays' actual origins (float32 values, exact in float64) and the
rectangle of their actual (u, v) (float64 quotients, padded by UV_PAD for their rounding), all on
one face. Every point a ray of the cell reaches is o + s w with w = (u, v, +-1) in face
coordinates and s = t |d_k| >= 0.

Candidates (conservative, float64): a triangle is kept when its box, widened by 2 e with
e = (max |origin| of the cell + abs_max) 2^-20 (the BVH's box slack, geometry.BOX_SLACK_REL: the
triangle test decides hits for a triangle moved by up to e; the second e covers the float64
rounding here many times over), meets the beam's swept set: along k the box gives the range
[s0, s1] of s (s >= 0), and along i (j) the points lie in [o_lo + min(s u), o_hi + max(s u)]
over s in [s0, s1], u in [u0, u1] (interval products, corners). That is a necessary condition for
any point of the beam to lie in the box, so every triangle whose test can report a hit for a ray
of the cell is a candidate. The BVH's wide nodes are walked with the same test (it is monotone in
the box: a node box contains its triangles' boxes), so a cell costs one beam traversal of the tree.

A cell whose candidates exceed max_candidates (or whose walk overflows the local stack, or that
holds invalid rays) is marked -1: its rays take the BVH's own traversal. Each list is sorted by
its candidates' beam entry (the lower bound s0 of s above, rounded down to float32); a ray tests
them in that order and stops at the first entry beyond t_best |d_k| (1 + 2^-16): a hit the test
reports lies at a true s >= that entry, and its t is within 2^-20 of s / |d_k|. Results: the
nearest of the tested candidates by test_prim (t identical to brute force's; the prim of equal-t
ties may differ, as for the BVH); any-hit stops at the first hit. The assumption behind e is the BVH's own
(kernels/light_buffer.py states it): no proof covers rays grazing a triangle's plane, the tests
(brute force, every ray) do."""

import warp as wp

from .bvh import BvhHandle, bvh_any_hit, bvh_closest_hit, bvh_ray, f32_down, finish
from .geometry import (BOX_SLACK_REL, HitArrays, RayBatch, direction_scale, dominant_axis, empty_hit, ray_flag,
                       ray_interval, ray_valid, record_bad_ray, store_hit, test_prim, tri_vertices64)

wp.set_module_options({"enable_backward": False, "fuse_fp": False})

BLOCK = wp.constant(64)  # rays per interleaved block of the trace kernel (as accel's INTERLEAVE_BLOCK)
UV_PAD = wp.constant(wp.float64(1.0e-12))  # of a float64 quotient d_i / |d_k| in [-1, 1] (error ~1e-16)
STACK = wp.constant(128)
StackI = wp.types.vector(length=128, dtype=wp.int32)
FALLBACK = wp.constant(-1)
ENTRY_PAD = wp.constant(wp.float64(1.0 + 2.0**-16))  # of t |d_k| against a candidate's entry s


@wp.struct
class ClassifyGrid:
    lo: wp.vec3d  # the BVH's root box: the origin grid
    inv_size: wp.vec3d  # R / extent per axis (0 for a flat axis)
    res: int  # R: origin cells per axis
    dres: int  # D: (u, v) cells per face axis
    invalid_key: int  # 6 D^2 R^3: the key of invalid rays (they walk the BVH)


@wp.func
def face_uv(d: wp.vec3, k: int) -> wp.vec2d:
    a = wp.abs(wp.float64(d[k]))
    return wp.vec2d(wp.float64(d[(k + 1) % 3]) / a, wp.float64(d[(k + 2) % 3]) / a)


@wp.func
def grid_cell(x: wp.float64, lo: wp.float64, inv: wp.float64, n: int) -> int:
    c = int(0)
    f = (x - lo) * inv
    if f > wp.float64(0.0):
        c = int(wp.min(f, wp.float64(n - 1)))
    return c


@wp.kernel
def classify_kernel(g: ClassifyGrid, rays: RayBatch, validate: int, bad: wp.array(dtype=int), keys: wp.array(dtype=int),
                    vals: wp.array(dtype=int)):
    """keys[i]: ray i's 5D cell key (invalid_key for an invalid ray), vals[i] = i (to be sorted)."""
    i = wp.tid()
    o = rays.origins[i]
    d = rays.directions[i]
    t = ray_interval(rays, i)
    vals[i] = i
    if ray_flag(o, d, t[0], t[1]) != 0:
        if validate != 0:
            record_bad_ray(o, d, t[0], t[1], i, bad)
        keys[i] = g.invalid_key
        return
    k = dominant_axis(d)
    face = 2 * k
    if d[k] < 0.0:
        face += 1
    uv = face_uv(d, k)
    half = wp.float64(0.5) * wp.float64(g.dres)
    a = grid_cell(uv[0], wp.float64(-1.0), half, g.dres)
    b = grid_cell(uv[1], wp.float64(-1.0), half, g.dres)
    x = grid_cell(wp.float64(o[0]), g.lo[0], g.inv_size[0], g.res)
    y = grid_cell(wp.float64(o[1]), g.lo[1], g.inv_size[1], g.res)
    z = grid_cell(wp.float64(o[2]), g.lo[2], g.inv_size[2], g.res)
    keys[i] = (((face * g.dres + a) * g.dres + b) * g.res + x) * g.res * g.res + y * g.res + z


@wp.kernel
def cell_heads(keys: wp.array(dtype=int), heads: wp.array(dtype=int)):
    j = wp.tid()
    h = int(1)
    if j > 0:
        if keys[j] == keys[j - 1]:
            h = 0
    heads[j] = h


@wp.kernel
def cell_firsts(heads: wp.array(dtype=int), scan: wp.array(dtype=int), n: int, first: wp.array(dtype=int)):
    """first[c]: the first sorted ray of cell c (scan: inclusive scan of heads); first[cells] = n."""
    j = wp.tid()
    if heads[j] != 0:
        first[scan[j] - 1] = j
    if j == n - 1:
        first[scan[j]] = n


@wp.struct
class Beam:
    olo: wp.vec3d
    ohi: wp.vec3d
    uv: wp.vec4d  # u0, u1, v0, v1 (padded)
    face: int
    e: wp.float64  # the box widening of this cell's candidate test


@wp.func
def beam_of(g: ClassifyGrid, h: BvhHandle, keys: wp.array(dtype=int), vals: wp.array(dtype=int),
            origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3), j0: int, j1: int) -> Beam:
    b = Beam()
    key = keys[j0]
    rest = g.res * g.res * g.res
    b.face = key // (rest * g.dres * g.dres)
    k = b.face // 2
    big = wp.float64(1.0e300)
    olo = wp.vec3d(big, big, big)
    ohi = wp.vec3d(-big, -big, -big)
    uv = wp.vec4d(big, -big, big, -big)
    for j in range(j0, j1):
        r = vals[j]
        o = wp.vec3d(origins[r])
        for c in range(3):
            olo[c] = wp.min(olo[c], o[c])
            ohi[c] = wp.max(ohi[c], o[c])
        q = face_uv(directions[r], k)
        uv[0] = wp.min(uv[0], q[0])
        uv[1] = wp.max(uv[1], q[0])
        uv[2] = wp.min(uv[2], q[1])
        uv[3] = wp.max(uv[3], q[1])
    b.olo = olo
    b.ohi = ohi
    b.uv = wp.vec4d(uv[0] - UV_PAD, uv[1] + UV_PAD, uv[2] - UV_PAD, uv[3] + UV_PAD)
    m = wp.float64(0.0)
    for c in range(3):
        m = wp.max(m, wp.max(wp.abs(olo[c]), wp.abs(ohi[c])))
    b.e = wp.float64(2.0) * (m + wp.float64(h.abs_max)) * wp.float64(BOX_SLACK_REL)
    return b


@wp.func
def product_range(s0: wp.float64, s1: wp.float64, u0: wp.float64, u1: wp.float64) -> wp.vec2d:
    p = s0 * u0
    q = s0 * u1
    r = s1 * u0
    s = s1 * u1
    return wp.vec2d(wp.min(wp.min(p, q), wp.min(r, s)), wp.max(wp.max(p, q), wp.max(r, s)))


@wp.func
def beam_entry(b: Beam, lo: wp.vec3d, hi: wp.vec3d) -> wp.float64:
    """A lower bound of s over the points o + s w (s >= 0) of the beam in the box [lo, hi] widened
    by b.e; -1 when there are none."""
    k = b.face // 2
    i = (k + 1) % 3
    j = (k + 2) % 3
    blo = lo - wp.vec3d(b.e, b.e, b.e)
    bhi = hi + wp.vec3d(b.e, b.e, b.e)
    s0 = wp.float64(0.0)
    s1 = wp.float64(0.0)
    if b.face % 2 == 0:
        s0 = blo[k] - b.ohi[k]
        s1 = bhi[k] - b.olo[k]
    else:
        s0 = b.olo[k] - bhi[k]
        s1 = b.ohi[k] - blo[k]
    s0 = wp.max(s0, wp.float64(0.0))
    miss = wp.float64(-1.0)
    if not (s0 <= s1):
        return miss
    pu = product_range(s0, s1, b.uv[0], b.uv[1])
    if not (b.olo[i] + pu[0] <= bhi[i] and b.ohi[i] + pu[1] >= blo[i]):
        return miss
    pv = product_range(s0, s1, b.uv[2], b.uv[3])
    if not (b.olo[j] + pv[0] <= bhi[j] and b.ohi[j] + pv[1] >= blo[j]):
        return miss
    return s0


@wp.func
def slot_box(h: BvhHandle, s: int):
    p0, p1, p2 = tri_vertices64(h.tris, s)
    lo = wp.vec3d()
    hi = wp.vec3d()
    for c in range(3):
        lo[c] = wp.min(wp.min(p0[c], p1[c]), p2[c])
        hi[c] = wp.max(wp.max(p0[c], p1[c]), p2[c])
    return lo, hi


@wp.func
def gather(h: BvhHandle, b: Beam, cap: int, write: int, base: int, out: wp.array(dtype=int),
           entry: wp.array(dtype=float)) -> int:
    """Walks the wide tree with the beam: the number of candidate slots (written to out[base:], their
    beam_entry rounded down to entry[base:], when write != 0), or -1 when they exceed cap or the
    stack overflows."""
    count = int(0)
    if h.num_wnodes == 0:
        return count
    if beam_entry(b, wp.vec3d(h.root_lo), wp.vec3d(h.root_hi)) < wp.float64(0.0):
        return count
    st = StackI()
    sp = int(1)
    st[0] = 0
    mask = (1 << h.leaf_bits) - 1
    while sp > 0:
        sp -= 1
        cur = st[sp]
        if cur < 0:
            v = -1 - cur
            first = v >> h.leaf_bits
            for s in range(first, first + (v & mask) + 1):
                lo, hi = slot_box(h, s)
                e0 = beam_entry(b, lo, hi)
                if e0 >= wp.float64(0.0):
                    if count >= cap:
                        return FALLBACK
                    if write != 0:
                        out[base + count] = s
                        entry[base + count] = f32_down(e0)
                    count += 1
        else:
            node = h.wnodes[cur]
            for c in range(4):
                if node.count[c] >= 0:
                    lo = wp.vec3d(wp.float64(node.lo_x[c]), wp.float64(node.lo_y[c]), wp.float64(node.lo_z[c]))
                    hi = wp.vec3d(wp.float64(node.hi_x[c]), wp.float64(node.hi_y[c]), wp.float64(node.hi_z[c]))
                    if beam_entry(b, lo, hi) >= wp.float64(0.0):
                        if sp >= STACK:
                            return FALLBACK
                        st[sp] = node.ref[c]
                        sp += 1
    return count


@wp.kernel
def count_candidates(g: ClassifyGrid, h: BvhHandle, keys: wp.array(dtype=int), vals: wp.array(dtype=int),
                     origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
                     first: wp.array(dtype=int), cap: int, counts: wp.array(dtype=int), sizes: wp.array(dtype=int),
                     empty_f: wp.array(dtype=float)):
    """counts[c]: cell c's candidates (-1: its rays walk the BVH); sizes[c] = max(counts[c], 0)."""
    c = wp.tid()
    j0 = first[c]
    n = int(FALLBACK)
    if keys[j0] != g.invalid_key:
        b = beam_of(g, h, keys, vals, origins, directions, j0, first[c + 1])
        n = gather(h, b, cap, 0, 0, counts, empty_f)
    counts[c] = n
    sizes[c] = wp.max(n, 0)


@wp.kernel
def cut_to_budget(sizes: wp.array(dtype=int), offsets: wp.array(dtype=int), budget: int,
                  counts: wp.array(dtype=int)):
    """Cells whose list would end beyond the global reference budget walk the BVH (a suffix of the
    cells: offsets grow, so the kept cells' offsets stay valid)."""
    c = wp.tid()
    if offsets[c] + sizes[c] > budget:
        counts[c] = FALLBACK


@wp.func
def sort_segment(entry: wp.array(dtype=float), cands: wp.array(dtype=int), base: int, n: int):
    """Shell sort (Knuth's gaps 1, 4, 13, ...) of entry[base:base + n] ascending, cands alongside."""
    gap = int(1)
    while gap < n // 3:
        gap = 3 * gap + 1
    while gap > 0:
        for i in range(base + gap, base + n):
            ke = entry[i]
            kc = cands[i]
            j = i
            while j >= base + gap:
                if entry[j - gap] <= ke:
                    break
                entry[j] = entry[j - gap]
                cands[j] = cands[j - gap]
                j -= gap
            entry[j] = ke
            cands[j] = kc
        gap = gap // 3


@wp.kernel
def emit_candidates(g: ClassifyGrid, h: BvhHandle, keys: wp.array(dtype=int), vals: wp.array(dtype=int),
                    origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
                    first: wp.array(dtype=int), counts: wp.array(dtype=int), offsets: wp.array(dtype=int),
                    cands: wp.array(dtype=int), entry: wp.array(dtype=float)):
    """Cell c's candidate slots, nearest beam entry first (Arvo & Kirk's sorted candidate lists)."""
    c = wp.tid()
    n = counts[c]
    if n <= 0:
        return
    j0 = first[c]
    b = beam_of(g, h, keys, vals, origins, directions, j0, first[c + 1])
    gather(h, b, n, 1, offsets[c], cands, entry)
    sort_segment(entry, cands, offsets[c], n)


@wp.kernel
def trace_cells(h: BvhHandle, vals: wp.array(dtype=int), n_rays: int, first: wp.array(dtype=int), cells: int,
                counts: wp.array(dtype=int), offsets: wp.array(dtype=int), cands: wp.array(dtype=int),
                entry: wp.array(dtype=float), rays: RayBatch, any_hit: int, first_block: int, stride: int,
                out: HitArrays, ray_cell: wp.array(dtype=int), bad: wp.array(dtype=int)):
    """Sorted ray j (blocks interleaved over host threads as the trace kernel): its cell's
    candidates, or the BVH's traversal for a cell marked -1. ray_cell[ray]: its cell (-1: BVH)."""
    tid = wp.tid()
    j = ((tid // BLOCK) * stride + first_block) * BLOCK + tid % BLOCK
    if j >= n_rays:  # vals is twice as long (the radix sort's scratch half)
        return
    # the cell of sorted ray j: the last c with first[c] <= j (binary search)
    lo = int(0)
    hi = cells
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if first[mid] <= j:
            lo = mid
        else:
            hi = mid
    c = lo
    i = vals[j]
    t = ray_interval(rays, i)
    # the trace kernel's exact power-of-two rescale (same results as accel.trace)
    s = direction_scale(rays.directions[i])
    d = rays.directions[i] * s
    o = rays.origins[i]
    n = counts[c]
    r = empty_hit()
    if n < 0:
        ray_cell[i] = -1
        if any_hit != 0:
            r = bvh_any_hit(h, o, d, t[0] / s, t[1] / s)
        else:
            r = bvh_closest_hit(h, o, d, t[0] / s, t[1] / s)
    else:
        ray_cell[i] = c
        ray = bvh_ray(h, o, d)
        tmin = t[0] / s
        if ray_valid(ray) and tmin <= t[1] / s:
            r.t = t[1] / s
            r.cost = 1
            base = offsets[c]
            # s of a point o + t d is t |d_k|; a candidate entered at s >= entry[q] reports t >= about
            # entry[q] / |d_k| (to the triangle test's 2^-20): once that exceeds the best t (or
            # tmax), no later candidate can hit closer (ENTRY_PAD: a wide margin)
            dk = wp.float64(wp.abs(d[dominant_axis(d)])) * ENTRY_PAD
            for q in range(base, base + n):
                if wp.float64(r.t) * dk < wp.float64(entry[q]):
                    break
                r = test_prim(h.tris, ray, cands[q], tmin, r)
                if any_hit != 0 and r.prim >= 0:
                    break
            r = finish(h, r)
    store_hit(out, i, r.t * s, r.prim, r.u, r.v, r.cost, r.tests)
    if r.capped != 0:
        wp.atomic_add(bad, 3, 1)
