"""Instances (two-level scenes): a top-level BVH over instance boxes, each instance a bottom-level
structure of any kind seen through an affine transform.

Build (every pass a kernel; the host reads back only the tree depth):
  world_boxes   8 corners of each bottom structure's scene box through the float64 transform,
                rounded outward to float32
  centroid_bounds / morton_codes   30-bit Morton codes of the box centres
  wp.utils.radix_sort_pairs        instances in Morton order (ties: by index, see _delta)
  karras_tree   Karras 2012 binary radix tree: n - 1 interior nodes, node 0 the root, fully parallel
  node_depths / refit_level        child boxes stored in their parent, refitted one level per
                launch from the deepest level up (no atomics between threads: CUDA-safe)
update_transforms refits (world_boxes, permute, refit_level) or rebuilds the same way.

Query: the world ray walks the top tree (ordered traversal, far child on a 64-entry stack: a radix
tree over 30-bit codes + 32-bit index ties is at most 63 levels deep). At a leaf the ray is taken
into object space with the instance's float32 inverse (o' = M o + c, d' = M d: d' is not normalised,
so t is the same parameter in both spaces), scaled by an exact power of two (direction_scale) and
handed to the bottom kind's own closest-hit / any-hit @wp.func with the interval [tmin, best_t).

The top-level box test is conservative for the *object-space* ray: the slab origins are moved by
slack_o * max|o| + slack_abs (computed per build from the transforms, see warp_accel/instances.py),
which covers the float32 transform error of the ray and the bottom structure's own box slack.

The handle and queries are specialised per bottom kind (handle type + query functions), like the
library's trace kernels: ``instance_queries(handle_type, closest_fn, any_fn)``. The public names
``instances_closest_hit`` / ``instances_any_hit`` are Warp overloads, one per specialisation made so
far (every built Instances object has its overload): ``instances_closest_hit(inst.handle, o, d,
tmin, tmax) -> InstanceHit`` in a user kernel."""

import warp as wp

from .geometry import INF, SLAB_PAD, direction_scale, make_ray, ray_box, ray_valid, with_box_slack

# no gradients through a build or a query: skip the backward kernels (compile time)
wp.set_module_options({"enable_backward": False})

TOP_STACK_SIZE = wp.constant(64)
TopStackI = wp.types.vector(length=64, dtype=wp.int32)
TopStackF = wp.types.vector(length=64, dtype=wp.float32)
MORTON_BITS = 10  # per axis: 30-bit codes
# outward rounding of float64 box corners to float32: moving by 2^-22 relative before the cast
# (which rounds by at most 2^-24 relative) keeps lo32 <= lo64 and hi32 >= hi64
OUTWARD_REL = wp.constant(2.0**-22)


@wp.struct
class TopNode:
    """Interior node of the top-level tree: the boxes of both children (one load per visit) and the
    children's references (>= 0: interior node, < 0: leaf j = -1 - ref, j in Morton order)."""

    lo_l: wp.vec3
    hi_l: wp.vec3
    lo_r: wp.vec3
    hi_r: wp.vec3
    left: int
    right: int


@wp.struct
class TopLevel:
    """The top-level structure. Per-leaf arrays are in Morton order (leaf j); ``leaf_inst[j]`` is the
    instance's index in the caller's list."""

    nodes: wp.array(dtype=TopNode)  # n - 1 interior nodes (empty for one instance)
    root_box: wp.array(dtype=wp.vec3)  # [lo, hi] of everything
    leaf_lo: wp.array(dtype=wp.vec3)  # world box of leaf j
    leaf_hi: wp.array(dtype=wp.vec3)
    leaf_inv: wp.array(dtype=wp.mat33)  # world -> object: o' = inv * o + off, d' = inv * d
    leaf_off: wp.array(dtype=wp.vec3)
    leaf_bottom: wp.array(dtype=int)  # index into the handle's bottoms array
    leaf_inst: wp.array(dtype=int)
    root: int  # 0, or -1 (a single leaf) when there is one instance
    num_nodes: int  # interior + leaves: the traversal's step bound
    slack_o: float  # box slack of the world ray: with_box_slack(ray, slack_o * max|o| + slack_abs)
    slack_abs: float


@wp.struct
class InstanceHit:
    """Result of an instance query: as geometry.Hit plus the instance index (-1 on a miss); prim is
    the triangle index within that instance's scene; t is in units of the world direction."""

    t: float
    prim: int
    instance: int
    u: float
    v: float
    cost: int
    tests: int
    capped: int  # as geometry.Hit.capped


@wp.func
def empty_instance_hit() -> InstanceHit:
    """A miss with zero counters: InstanceHit() is value-initialised (zeros) by Warp's generated C++
    (T()), so only the fields that are not zero on a miss are set."""
    h = InstanceHit()
    h.t = INF
    h.prim = -1
    h.instance = -1
    return h


# ---------------------------------------------------------------- build kernels


@wp.func
def _outward_lo(x: wp.float64) -> float:
    return float(x - wp.abs(x) * wp.float64(OUTWARD_REL))


@wp.func
def _outward_hi(x: wp.float64) -> float:
    return float(x + wp.abs(x) * wp.float64(OUTWARD_REL))


@wp.kernel
def world_boxes(
    lin: wp.array(dtype=wp.mat33d),
    trans: wp.array(dtype=wp.vec3d),
    bottom_of: wp.array(dtype=int),
    bottom_lo: wp.array(dtype=wp.vec3),
    bottom_hi: wp.array(dtype=wp.vec3),
    out_lo: wp.array(dtype=wp.vec3),
    out_hi: wp.array(dtype=wp.vec3),
):
    """World box of instance i: the 8 corners of its bottom scene box through the float64 transform,
    rounded outward to float32."""
    i = wp.tid()
    a = lin[i]
    b = trans[i]
    blo = bottom_lo[bottom_of[i]]
    bhi = bottom_hi[bottom_of[i]]
    big = wp.float64(1.0e308)
    lo = wp.vec3d(big, big, big)
    hi = wp.vec3d(-big, -big, -big)
    for k in range(8):
        cx = wp.float64(blo[0])
        cy = wp.float64(blo[1])
        cz = wp.float64(blo[2])
        if (k & 1) != 0:
            cx = wp.float64(bhi[0])
        if (k & 2) != 0:
            cy = wp.float64(bhi[1])
        if (k & 4) != 0:
            cz = wp.float64(bhi[2])
        p = a * wp.vec3d(cx, cy, cz) + b
        lo = wp.min(lo, p)
        hi = wp.max(hi, p)
    out_lo[i] = wp.vec3(_outward_lo(lo[0]), _outward_lo(lo[1]), _outward_lo(lo[2]))
    out_hi[i] = wp.vec3(_outward_hi(hi[0]), _outward_hi(hi[1]), _outward_hi(hi[2]))


@wp.kernel
def centroid_bounds(lo: wp.array(dtype=wp.vec3), hi: wp.array(dtype=wp.vec3), out: wp.array(dtype=float)):
    """out = (min x, min y, min z, max x, max y, max z) of the box centres; out starts at (+inf, -inf)."""
    i = wp.tid()
    c = (lo[i] + hi[i]) * 0.5
    for k in range(3):
        wp.atomic_min(out, k, c[k])
        wp.atomic_max(out, 3 + k, c[k])


@wp.func
def _spread10(x: int) -> int:
    """Bits 0..9 of x moved to bits 0, 3, 6, ..., 27."""
    v = x & 1023
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    v = (v | (v << 2)) & 0x09249249
    return v


@wp.func
def _quantise(x: float, lo: float, hi: float) -> int:
    e = hi - lo
    if not (e > 0.0):
        return 0
    q = int((x - lo) / e * 1023.0 + 0.5)
    return wp.clamp(q, 0, 1023)


@wp.kernel
def morton_codes(
    lo: wp.array(dtype=wp.vec3),
    hi: wp.array(dtype=wp.vec3),
    bounds: wp.array(dtype=float),
    keys: wp.array(dtype=int),
    values: wp.array(dtype=int),
):
    i = wp.tid()
    c = (lo[i] + hi[i]) * 0.5
    qx = _quantise(c[0], bounds[0], bounds[3])
    qy = _quantise(c[1], bounds[1], bounds[4])
    qz = _quantise(c[2], bounds[2], bounds[5])
    keys[i] = (_spread10(qx) << 2) | (_spread10(qy) << 1) | _spread10(qz)
    values[i] = i


@wp.func
def _clz31(x: int) -> int:
    """Leading zeros of a non-negative int32 (bit 31 is always zero: result >= 1; 32 for x = 0)."""
    if x == 0:
        return 32
    n = int(1)
    b = int(30)
    while b >= 0 and ((x >> b) & 1) == 0:
        n += 1
        b -= 1
    return n


@wp.func
def _delta(codes: wp.array(dtype=int), n: int, i: int, j: int) -> int:
    """Karras' common-prefix length of keys i and j (-1 outside [0, n)); equal codes are told apart
    by their indices, so every key is unique."""
    if j < 0 or j >= n:
        return -1
    a = codes[i]
    b = codes[j]
    if a == b:
        return 32 + _clz31(i ^ j)
    return _clz31(a ^ b)


@wp.kernel
def karras_tree(
    codes: wp.array(dtype=int),
    n: int,
    nodes: wp.array(dtype=TopNode),
    node_parent: wp.array(dtype=int),
):
    """Interior node i of the binary radix tree over the sorted keys (Karras 2012, fig. 4)."""
    i = wp.tid()
    dir = int(1)
    if _delta(codes, n, i, i + 1) < _delta(codes, n, i, i - 1):
        dir = -1
    dmin = _delta(codes, n, i, i - dir)
    lmax = int(2)
    while _delta(codes, n, i, i + lmax * dir) > dmin:
        lmax = lmax * 2
    l = int(0)
    t = lmax // 2
    while t >= 1:
        if _delta(codes, n, i, i + (l + t) * dir) > dmin:
            l = l + t
        t = t // 2
    j = i + l * dir
    dnode = _delta(codes, n, i, j)
    s = int(0)
    t = l
    done = int(0)
    while done == 0:
        t = (t + 1) >> 1
        if _delta(codes, n, i, i + (s + t) * dir) > dnode:
            s = s + t
        if t <= 1:
            done = 1
    gamma = i + s * dir + wp.min(dir, 0)
    node = TopNode()
    if wp.min(i, j) == gamma:
        node.left = -1 - gamma
    else:
        node.left = gamma
        node_parent[gamma] = i
    if wp.max(i, j) == gamma + 1:
        node.right = -2 - gamma
    else:
        node.right = gamma + 1
        node_parent[gamma + 1] = i
    nodes[i] = node


@wp.kernel
def node_depths(node_parent: wp.array(dtype=int), depth: wp.array(dtype=int), max_depth: wp.array(dtype=int)):
    i = wp.tid()
    dep = int(0)
    p = node_parent[i]
    while p >= 0 and dep < 1024:
        dep += 1
        p = node_parent[p]
    depth[i] = dep
    wp.atomic_max(max_depth, 0, dep)


@wp.kernel
def permute_leaves(
    order: wp.array(dtype=int),
    lo: wp.array(dtype=wp.vec3),
    hi: wp.array(dtype=wp.vec3),
    inv: wp.array(dtype=wp.mat33),
    off: wp.array(dtype=wp.vec3),
    bottom_of: wp.array(dtype=int),
    leaf_lo: wp.array(dtype=wp.vec3),
    leaf_hi: wp.array(dtype=wp.vec3),
    leaf_inv: wp.array(dtype=wp.mat33),
    leaf_off: wp.array(dtype=wp.vec3),
    leaf_bottom: wp.array(dtype=int),
    leaf_inst: wp.array(dtype=int),
):
    j = wp.tid()
    i = order[j]
    leaf_lo[j] = lo[i]
    leaf_hi[j] = hi[i]
    leaf_inv[j] = inv[i]
    leaf_off[j] = off[i]
    leaf_bottom[j] = bottom_of[i]
    leaf_inst[j] = i


@wp.func
def _ref_box(nodes: wp.array(dtype=TopNode), leaf_lo: wp.array(dtype=wp.vec3), leaf_hi: wp.array(dtype=wp.vec3),
             ref: int):
    if ref < 0:
        return leaf_lo[-1 - ref], leaf_hi[-1 - ref]
    c = nodes[ref]
    return wp.min(c.lo_l, c.lo_r), wp.max(c.hi_l, c.hi_r)


@wp.kernel
def refit_level(
    level: int,
    depth: wp.array(dtype=int),
    nodes: wp.array(dtype=TopNode),
    leaf_lo: wp.array(dtype=wp.vec3),
    leaf_hi: wp.array(dtype=wp.vec3),
):
    """Child boxes of the interior nodes at depth ``level`` (their children were done before)."""
    i = wp.tid()
    if depth[i] != level:
        return
    node = nodes[i]
    lo, hi = _ref_box(nodes, leaf_lo, leaf_hi, node.left)
    node.lo_l = lo
    node.hi_l = hi
    lo2, hi2 = _ref_box(nodes, leaf_lo, leaf_hi, node.right)
    node.lo_r = lo2
    node.hi_r = hi2
    nodes[i] = node


@wp.kernel
def root_box(nodes: wp.array(dtype=TopNode), leaf_lo: wp.array(dtype=wp.vec3), leaf_hi: wp.array(dtype=wp.vec3),
             root: int, out: wp.array(dtype=wp.vec3)):
    lo, hi = _ref_box(nodes, leaf_lo, leaf_hi, root)
    out[0] = lo
    out[1] = hi


# ---------------------------------------------------------------- queries, specialised per bottom kind

# the public overloads live in their own Warp module: adding one must not mark the build kernels above
# as modified (that would recompile them)
PUBLIC_MODULE = "warp_accel.kernels.instances.queries"
_variants: dict = {}


def _make_query(H, bottom_fn, any_hit: int, module):
    """The top-level traversal for handle type H, calling bottom_fn (the bottom kind's closest-hit or
    any-hit query) per candidate instance. any_hit is a compile-time constant (wp.static)."""
    ANY = int(any_hit)

    def query(h: H, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> InstanceHit:
        res = empty_instance_hit()
        ray = make_ray(o, d)
        if not (ray_valid(ray) and tmin <= tmax):
            return res
        m = wp.max(wp.max(wp.abs(o[0]), wp.abs(o[1])), wp.abs(o[2]))
        ray = with_box_slack(ray, h.top.slack_o * m + h.top.slack_abs)
        best_t = tmax
        res.cost = 1
        rb = ray_box(ray, h.top.root_box[0], h.top.root_box[1], tmin, best_t)
        if not (rb[0] <= rb[1]):
            return res
        st_i = TopStackI()
        st_t = TopStackF()
        sp = int(0)
        cur = h.top.root
        steps = int(0)
        while True:
            if steps >= h.top.num_nodes:
                res.capped = 1  # every node is visited at most once: never expected
                break
            steps += 1
            have = int(0)
            nxt = int(0)
            if cur < 0:
                j = -1 - cur
                minv = h.top.leaf_inv[j]
                oo = minv * o + h.top.leaf_off[j]
                dd = minv * d
                s = direction_scale(dd)  # exact power of two: t scales back exactly
                sub = bottom_fn(h.bottoms[h.top.leaf_bottom[j]], oo, dd * s, tmin / s, best_t / s)
                res.cost += sub.cost
                res.tests += sub.tests
                res.capped = res.capped | sub.capped
                if sub.prim != -1:
                    best_t = sub.t * s
                    res.prim = sub.prim
                    res.u = sub.u
                    res.v = sub.v
                    res.instance = h.top.leaf_inst[j]
                    if wp.static(ANY != 0):
                        break
            else:
                node = h.top.nodes[cur]
                res.cost += 2
                bl = ray_box(ray, node.lo_l, node.hi_l, tmin, best_t)
                br = ray_box(ray, node.lo_r, node.hi_r, tmin, best_t)
                hl = bl[0] <= bl[1]
                hr = br[0] <= br[1]
                if hl and hr:
                    have = 1
                    if bl[0] <= br[0]:
                        nxt = node.left
                        st_i[sp] = node.right
                        st_t[sp] = br[0]
                    else:
                        nxt = node.right
                        st_i[sp] = node.left
                        st_t[sp] = bl[0]
                    sp += 1
                elif hl:
                    have = 1
                    nxt = node.left
                elif hr:
                    have = 1
                    nxt = node.right
            while have == 0 and sp > 0:
                sp -= 1
                if st_t[sp] <= best_t * SLAB_PAD:  # the entry t is rounded: compare as ray_box does
                    have = 1
                    nxt = st_i[sp]
            if have == 0:
                break
            cur = nxt
        if res.prim != -1:
            res.t = best_t
        return res

    return wp.func(query, module=module)


def _register_public(any_hit: int, H, fn):
    """Adds ``instances_closest_hit(h: H, ...)`` (or instances_any_hit) as a Warp overload: Warp adds
    an overload when the calling scope already holds a Function of that name."""

    def instances_closest_hit(h: H, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> InstanceHit:
        """Closest hit in [tmin, tmax) over all instances (InstanceHit: t, prim, instance, u, v)."""
        return fn(h, o, d, tmin, tmax)

    def instances_any_hit(h: H, o: wp.vec3, d: wp.vec3, tmin: float, tmax: float) -> InstanceHit:
        """Any hit in [tmin, tmax) (occlusion); prim/instance name the hit found first."""
        return fn(h, o, d, tmin, tmax)

    wrapper = instances_any_hit if any_hit else instances_closest_hit
    wrapper.__qualname__ = wrapper.__name__
    return _add_overload(wrapper.__name__, wrapper)


def _add_overload(name, f):
    # the local variable named like the function is what wp.func looks up (caller's f_locals)
    existing = globals().get(name)
    if name == "instances_closest_hit":
        instances_closest_hit = existing  # noqa: F841
    else:
        instances_any_hit = existing  # noqa: F841
    g = wp.func(f, module=PUBLIC_MODULE)
    globals()[name] = g
    return g


def instance_queries(handle_type, closest_fn, any_fn):
    """(InstancesHandle struct type, closest-hit func, any-hit func) for bottoms of ``handle_type``
    queried with ``closest_fn`` / ``any_fn`` (cached). The handle has fields ``top`` (TopLevel) and
    ``bottoms`` (wp.array of handle_type). The funcs are also registered as overloads of the public
    ``instances_closest_hit`` / ``instances_any_hit``."""
    key = (handle_type, closest_fn, any_fn)
    if key in _variants:
        return _variants[key]
    tag = len(_variants)
    base = getattr(handle_type, "key", "bottom")
    name = f"InstancesHandle_{base}_{tag}"
    ns = {
        "__annotations__": {"top": TopLevel, "bottoms": wp.array(dtype=handle_type)},
        "__module__": __name__,
        "__qualname__": name,
        "__doc__": f"Instances over bottom structures of type {base}: top level + bottom handles.",
    }
    module = wp.get_module(f"{__name__}.variant{tag}")
    H = wp.struct(type(name, (), ns), module=module)
    closest = _make_query(H, closest_fn, 0, module)
    anyq = _make_query(H, any_fn, 1, module)
    _register_public(0, H, closest)
    _register_public(1, H, anyq)
    _variants[key] = (H, closest, anyq)
    return _variants[key]


# the public names exist from import on: the overload for brute-force bottoms
def _init_public():
    from .brute_force import BruteForce, brute_force_any_prescaled, brute_force_closest_prescaled

    # the pair brute force's trace_funcs gives (so an Instances over brute force reuses this variant)
    instance_queries(BruteForce, brute_force_closest_prescaled, brute_force_any_prescaled)


_init_public()

__all__ = ["InstanceHit", "TopLevel", "TopNode", "instance_queries", "instances_any_hit", "instances_closest_hit"]
