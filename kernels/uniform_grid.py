"""Uniform grid (lecture: "Regular 3D Grids"): build kernels and the 3D-DDA traversal side by side.

Layout: the grid box [lo, lo + res * cell_size] is split into res.x * res.y * res.z cells, linear
index c = (z * res.y + y) * res.x + x. ``ranges[c] = (begin, end)`` indexes ``refs``, the primitive
ids of the triangles overlapping cell c (exact triangle/box test), ascending within a cell.

Build: count (exact overlaps per triangle) -> exclusive scan -> emit (cell, prim) pairs ->
radix sort by cell (stable, so prims stay ascending) -> ranges from the sorted keys (grid.py).

Traversal: the conservative 3D-DDA of grid.py (the cells that the ray widened to a small cube, an
error bound, touches), with deferred acceptance: a hit found beyond the current cell only shortens
the search (design note 3.2).
"""

import warp as wp

from .geometry import INF, Hit, Ray, Triangles, intersect_triangle, ray_queries
from .distance_field import jump_time, walk_next_or_jump
from .grid import MAILBOX_MASK, fat_walk_next, grid_walk_open, mailbox_vec, walk_result, walk_start



@wp.struct
class UniformGrid:
    tris: Triangles
    ranges: wp.array(dtype=wp.vec2i)  # per cell [begin, end) into refs
    refs: wp.array(dtype=wp.int32)
    lo: wp.vec3  # grid box minimum corner (plane 0 on every axis)
    cell_size: wp.vec3
    inv_cell_size: wp.vec3
    res: wp.vec3i
    max_steps: int  # loop bound: a DDA walk visits at most res.x + res.y + res.z - 2 cells (+ the jumps)
    mailbox: int
    dist: wp.array(dtype=wp.uint8)  # per cell its clearance (distance_field.py); empty when off


# ---------------------------------------------------------------- build kernels
# count_refs / emit_refs (exact cell overlaps per triangle, (cell, prim) pairs) live in grid.py: the
# hashed grid emits the same pairs
@wp.kernel
def ranges_from_offsets(offsets: wp.array(dtype=int), ranges: wp.array(dtype=wp.vec2i)):
    """ranges[c] = cell c's [begin, end) from the CSR offsets of the sorted keys (grid.sorted_key_offsets);
    empty cells (0, 0)."""
    c = wp.tid()
    a = offsets[c]
    b = offsets[c + 1]
    if a == b:
        a = 0
        b = 0
    ranges[c] = wp.vec2i(a, b)


# ---------------------------------------------------------------- traversal
def make_uniform_grid_query(distance_field: bool, mailbox=None):
    """The traversal with or without the distance field's jumps, chosen at compile time: a run-time
    switch cost the plain walk 5-13 % (measured on the bunny, Sponza and the birch). ``mailbox``
    True / False compiles the mailbox in or out; None reads the grid's flag at run time (the
    class-level queries, for any built grid: the mailbox changes which tests run, never a hit)."""
    runtime_mailbox = mailbox is None
    static_mailbox = bool(mailbox)

    @wp.func
    def uniform_grid_query(g: UniformGrid, ray: Ray, tmin: float, tmax: float, any_hit: int) -> Hit:
        """Conservative 3D-DDA (grid.FatWalk): every cell that the cube of half-size rho swept along the
        ray touches is visited once, in the order its leading face reaches them; the walk stops once the
        next entry time is >= the best t. With the distance field an empty cell of clearance >= 2 makes
        the walk jump over the empty cube around it (distance_field.py)."""
        walking, w, rho, t_exit, early = grid_walk_open(g.tris, g.lo, g.cell_size, g.inv_cell_size, g.res,
                                                        g.max_steps, ray, tmin, tmax, any_hit)
        if not walking:
            return early

        best_t, best_u, best_v, best_p, cost, tests = walk_start(tmax)
        use_mb = g.mailbox
        if not wp.static(runtime_mailbox):
            use_mb = wp.static(1 if static_mailbox else 0)
        mb = mailbox_vec(-1)
        ranges = g.ranges
        refs = g.refs
        tris = g.tris
        go = bool(True)
        while go:
            r = ranges[w.c]
            cost += 1
            j = r[0]
            e = r[1]
            hit_any = bool(False)
            # grid.refs_hit's loop with the mailbox inline: through a function the mailbox is copied in
            # and out at every cell, which cost this walk ~20 % (bathroom, bunny primary rays)
            while j < e:
                prim = refs[j]
                j += 1
                if use_mb != 0:
                    slot = prim & MAILBOX_MASK
                    if mb[slot] == prim:
                        continue
                    mb[slot] = prim
                q = intersect_triangle(tris, ray, prim, tmin, best_t)
                tests += 1
                if q[0] < best_t:
                    best_t = q[0]
                    best_u = q[1]
                    best_v = q[2]
                    best_p = prim
                    if any_hit != 0:
                        hit_any = True
                        break
            if hit_any:
                break
            if wp.static(distance_field):
                tj = -INF
                if r[0] == r[1]:
                    tj = jump_time(g.dist, w, ray, rho)
                w, go = walk_next_or_jump(w, best_t, tj, t_exit, g.lo, g.cell_size, g.inv_cell_size, g.res, ray,
                                          rho)
            else:
                w, go = fat_walk_next(w, best_t)

        # the walk's guard (never expected) reached: say so
        return walk_result(best_t, best_u, best_v, best_p, cost, tests, wp.where(w.steps >= w.max_steps, 1, 0))

    return uniform_grid_query


uniform_grid_query = make_uniform_grid_query(False)


# the in-kernel queries: any direction length, and the pair for the trace kernel's prescaled directions;
# (distance_field, mailbox) -> the built grid's own, both compiled in
QUERIES = {(df, mb): ray_queries(make_uniform_grid_query(df, mb), UniformGrid) for df in (False, True)
           for mb in (False, True)}
# the class-level ones (any grid: the mailbox flag read at run time)
uniform_grid_closest_hit, uniform_grid_any_hit, uniform_grid_closest_prescaled, uniform_grid_any_prescaled = \
    ray_queries(uniform_grid_query, UniformGrid)
