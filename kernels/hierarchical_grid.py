"""Hierarchical grid by object size (the classic answer to "teapot in a stadium"): the triangles are
grouped by size, each group gets a uniform grid over the box of its own triangles with Cleary's
resolution for its own count, and a ray walks every layer, keeping the nearest hit.

Grouping: a triangle's size is the largest extent of its bounding box relative to the scene box's
largest extent E, binned in quarter octaves (bin b holds sizes in (2^-(b+1)/4, 2^-b/4] E; the last
bin also holds everything smaller, degenerate triangles included). Per bin: the triangle count and
the bin's bounding box. Every contiguous run of bins (bins i..j, big to small) is priced by a
cost model of the layer it would be (below), and a dynamic program picks the partition into at most
MAX_LAYERS contiguous groups of the least total cost; a group without triangles makes no layer.

Cost model (per random ray through the scene box, in units of one cell step; Crofton: a random line
through the scene box meets a convex box B with probability S(B) / S(scene)): a layer over box B
(padded like every grid box, grid.padded_box) with res = grid.cleary_resolution(ext, density * n)
costs C_BOX + C_SETUP * S(B) / S + (C_STEP * cells + C_TEST * refs) * S(cell) / S (C_BOX: every ray
calls every layer and tests its box, so a layer must save more than that), refs estimated per bin as
count * min((1 + s_b / h)^2, cells) (a triangle of size s crosses about (1 + s / h)^2 cells of size
h), s_b the bin's middle size and h the cell size over the layer's non-flat axes.

Traversal: the uniform grid's layer query (uniform_grid.uniform_grid_query: the conservative 3D-DDA)
per layer, finest layer first, each clipped to the best t so far (any-hit: stop at the first hit).
"""

import warp as wp

from .geometry import INF, Hit, Ray, empty_hit, ray_queries, ray_valid
from .grid import padded_box, cleary_resolution, tri_bounds
from .uniform_grid import UniformGrid, uniform_grid_query

# kernels here are build passes: no adjoints (the query funcs compile into the trace kernel's module)
wp.set_module_options({"enable_backward": False})

BINS_PER_OCTAVE = wp.constant(4)
NUM_BINS = 96  # 24 octaves: sizes below 2^-24 E (float32 resolution of the scene) share the last bin
NUM_BINS_C = wp.constant(NUM_BINS)
MAX_LAYERS = 3  # "big", "medium", "small"
MAX_LAYERS_C = wp.constant(MAX_LAYERS)
# cost model weights, in units of one cell step of the walk
C_STEP = wp.constant(1.0)
C_TEST = wp.constant(1.0)  # a triangle test (watertight or fast) costs about a fat-walk step
# a layer the ray enters: the layer call, ray-box, fat radius, walk start (each axis: divisions,
# floors, plane times), about as much as 8 steps
C_SETUP = wp.constant(8.0)
# every layer, whether the ray enters its box or not: the call and the ray-box test of its box
C_BOX = wp.constant(2.0)


@wp.struct
class HierarchicalGrid:
    """Up to MAX_LAYERS uniform grids (UniformGrid handles sharing the scene's Triangles; their refs
    are scene triangle ids), l0 the finest; layers of them are in use."""

    l0: UniformGrid
    l1: UniformGrid
    l2: UniformGrid
    layers: int


# ---------------------------------------------------------------- build: size statistics
@wp.func
def surface(e: wp.vec3) -> float:
    return 2.0 * (e[0] * e[1] + e[1] * e[2] + e[2] * e[0])


@wp.func
def size_bin(lo: wp.vec3, hi: wp.vec3, inv_scene: float) -> int:
    """Bin of a triangle with bounding box [lo, hi] (inv_scene = 1 / the scene's largest extent)."""
    e = hi - lo
    r = wp.max(wp.max(e[0], e[1]), e[2]) * inv_scene
    if not (r > 0.0):  # degenerate (a point), also NaN
        return NUM_BINS_C - 1
    x = -wp.log2(r) * float(BINS_PER_OCTAVE)
    if not (x < float(NUM_BINS_C - 1)):
        return NUM_BINS_C - 1
    return wp.max(int(x), 0)


@wp.func
def bin_size(b: int) -> float:
    """The middle size of bin b, relative to the scene's largest extent."""
    return wp.pow(2.0, -(float(b) + 0.5) / float(BINS_PER_OCTAVE))


@wp.func
def scene_scale(box: wp.array(dtype=float)):
    """(1 / the largest extent E of the scene box (min xyz, max xyz), the surface of the padded scene
    box in units of E^2): the model's lengths are relative to E, so nothing overflows."""
    lo = wp.vec3(box[0], box[1], box[2])
    hi = wp.vec3(box[3], box[4], box[5])
    e = hi - lo
    emax = wp.max(wp.max(e[0], e[1]), e[2])
    inv = float(1.0)
    if emax > 0.0:
        inv = 1.0 / emax
    plo, phi = padded_box(lo, hi)
    return inv, wp.max(surface((phi - plo) * inv), 1.0e-30)


@wp.kernel
def size_bins(verts: wp.array(dtype=wp.vec3), box: wp.array(dtype=float), bins: wp.array(dtype=int),
              counts: wp.array(dtype=int), boxes: wp.array(dtype=float)):
    """bins[p] = triangle p's size bin (box: the scene's triangle box, grid.scene_bounds); per bin the
    count and the box of its triangles (boxes: 6 per bin, started at (+inf, -inf); min/max atomics,
    so deterministic)."""
    p = wp.tid()
    lo, hi = tri_bounds(verts, p)
    inv_scene, _s = scene_scale(box)
    b = size_bin(lo, hi, inv_scene)
    bins[p] = b
    wp.atomic_add(counts, b, 1)
    for a in range(3):
        wp.atomic_min(boxes, 6 * b + a, lo[a])
        wp.atomic_max(boxes, 6 * b + 3 + a, hi[a])


@wp.func
def layer_cost(counts: wp.array(dtype=int), boxes: wp.array(dtype=float), i: int, j: int, density: float,
               max_res: int, inv_scene: float, scene_surface: float) -> float:
    """The cost model (module docstring) of one layer holding bins i..j; 0 without triangles. Lengths
    relative to the scene's largest extent (scene_surface too), so nothing overflows."""
    n = int(0)
    lo = wp.vec3(INF, INF, INF)
    hi = wp.vec3(-INF, -INF, -INF)
    for b in range(i, j + 1):
        c = counts[b]
        if c > 0:
            n += c
            lo = wp.min(lo, wp.vec3(boxes[6 * b], boxes[6 * b + 1], boxes[6 * b + 2]))
            hi = wp.max(hi, wp.vec3(boxes[6 * b + 3], boxes[6 * b + 4], boxes[6 * b + 5]))
    if n == 0:
        return 0.0
    plo, phi = padded_box(lo, hi)
    res = cleary_resolution(phi - plo, density * float(n), max_res)  # what the layer's build computes
    ext = (phi - plo) * inv_scene
    h = wp.vec3(ext[0] / float(res[0]), ext[1] / float(res[1]), ext[2] / float(res[2]))
    cells = float(res[0]) * float(res[1]) * float(res[2])
    # cell size over the axes that are split (a flat layer: its plane's cells)
    prod = float(1.0)
    k = int(0)
    for a in range(3):
        if res[a] > 1:
            prod = prod * h[a]
            k += 1
    hbar = wp.max(wp.max(ext[0], ext[1]), ext[2])
    if k > 0:
        hbar = wp.pow(prod, 1.0 / float(k))
    refs = float(0.0)
    for b in range(i, j + 1):
        g = 1.0 + bin_size(b) / hbar
        refs += float(counts[b]) * wp.min(g * g, cells)
    return C_BOX + (C_SETUP * surface(ext) + (C_STEP * cells + C_TEST * refs) * surface(h)) / scene_surface


@wp.kernel
def group_costs(counts: wp.array(dtype=int), boxes: wp.array(dtype=float), box: wp.array(dtype=float),
                density: float, max_res: int, costs: wp.array2d(dtype=float)):
    """costs[i, j] = layer_cost of bins i..j (i <= j; NUM_BINS x NUM_BINS threads)."""
    i, j = wp.tid()
    c = float(INF)
    if i <= j:
        inv_scene, scene_surface = scene_scale(box)
        c = layer_cost(counts, boxes, i, j, density, max_res, inv_scene, scene_surface)
    costs[i, j] = c


@wp.kernel
def choose_layers(counts: wp.array(dtype=int), costs: wp.array2d(dtype=float), forced: int,
                  nz: wp.array(dtype=int), dp: wp.array2d(dtype=float), arg: wp.array2d(dtype=int),
                  bin_layer: wp.array(dtype=int), layer_bins: wp.array(dtype=int), out: wp.array(dtype=float)):
    """One thread: the partition of the non-empty bins into at most MAX_LAYERS contiguous groups (or
    exactly min(forced, non-empty bins) when forced > 0) of the least total cost (dynamic program;
    fewer layers win ties). Writes bin_layer (layer of each bin; layer 0 the finest), layer_bins
    (first, last bin per layer) and out = (layers, chosen cost, cost of one layer)."""
    m = int(0)
    for b in range(NUM_BINS_C):
        if counts[b] > 0:
            nz[m] = b
            m += 1
    for b in range(NUM_BINS_C):
        bin_layer[b] = 0
    if m == 0:
        out[0] = 0.0
        out[1] = 0.0
        out[2] = 0.0
        return
    kmax = int(wp.min(MAX_LAYERS_C, m))
    if forced > 0:
        kmax = wp.min(forced, m)
    # dp[k, q]: least cost of the non-empty bins nz[0..q] in k + 1 groups; arg: the last group's start
    for q in range(m):
        dp[0, q] = costs[nz[0], nz[q]]
        arg[0, q] = 0
    for k in range(1, kmax):
        for q in range(m):
            best = float(INF)
            at = int(-1)
            for p in range(k, q + 1):
                c = dp[k - 1, p - 1] + costs[nz[p], nz[q]]
                if c < best:
                    best = c
                    at = p
            dp[k, q] = best
            arg[k, q] = at
    kk = kmax - 1
    if forced <= 0:
        kk = int(0)
        for k in range(1, kmax):
            if dp[k, m - 1] < dp[kk, m - 1]:
                kk = k
    # back from the finest group (layer 0) to the biggest
    q = int(m - 1)
    for layer in range(kk + 1):
        k = kk - layer
        p = arg[k, q]
        layer_bins[2 * layer] = nz[p]
        layer_bins[2 * layer + 1] = nz[q]
        for b in range(nz[p], nz[q] + 1):
            bin_layer[b] = layer
        q = p - 1
    out[0] = float(kk + 1)
    out[1] = dp[kk, m - 1]
    out[2] = dp[0, m - 1]


@wp.kernel
def layer_keys(bins: wp.array(dtype=int), bin_layer: wp.array(dtype=int), keys: wp.array(dtype=int),
               values: wp.array(dtype=int)):
    """(layer, triangle) pairs to sort: the triangles of each layer, ascending, after the sort."""
    p = wp.tid()
    keys[p] = bin_layer[bins[p]]
    values[p] = p


@wp.kernel
def gather_layer(verts: wp.array(dtype=wp.vec3), ids: wp.array(dtype=int), first: int,
                 out: wp.array(dtype=wp.vec3)):
    """The layer's triangles (ids[first:first + n]) in the (v0, v1, v2) layout its grid build reads."""
    k = wp.tid()
    p = ids[first + k]
    for c in range(3):
        out[3 * k + c] = verts[3 * p + c]


@wp.kernel
def layer_to_scene_ids(refs: wp.array(dtype=int), ids: wp.array(dtype=int), first: int):
    """A layer's references from its own triangle indices to scene triangle ids (ascending order and
    so the cells' order of tests is kept: ids are ascending within a layer)."""
    j = wp.tid()
    refs[j] = ids[first + refs[j]]


# ---------------------------------------------------------------- traversal
@wp.func
def add_layer(best: Hit, h: Hit) -> Hit:
    """best after one more layer's query h (run with tmax = best.t: a hit of h is nearer)."""
    r = best
    r.cost = best.cost + h.cost
    r.tests = best.tests + h.tests
    r.capped = wp.max(best.capped, h.capped)
    if h.prim >= 0:
        r.t = h.t
        r.prim = h.prim
        r.u = h.u
        r.v = h.v
    return r


@wp.func
def layer_at(g: HierarchicalGrid, k: int) -> UniformGrid:
    if k == 0:
        return g.l0
    if k == 1:
        return g.l1
    return g.l2


@wp.func
def hierarchical_grid_query(g: HierarchicalGrid, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
    """Every layer's walk, finest first, each clipped to the best t so far (a layer's query accepts
    tmin <= t < tmax); any-hit stops at the first layer that hits. One call site of the layer query
    in a loop: three would compile it three times where the compiler inlines it."""
    best = empty_hit()
    if not ray_valid(ray) or not (tmin <= tmax):
        return best
    for k in range(g.layers):
        if any_hit != 0 and best.prim >= 0:
            break
        best = add_layer(best, uniform_grid_query(layer_at(g, k), ray, tmin, wp.min(tmax, best.t), any_hit))
    return best


# the in-kernel queries: any direction length, and the pair for the trace kernel's prescaled directions
hierarchical_grid_closest_hit, hierarchical_grid_any_hit, hierarchical_grid_closest_prescaled, hierarchical_grid_any_prescaled = ray_queries(hierarchical_grid_query, HierarchicalGrid)
