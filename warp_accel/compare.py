"""Per-ray comparison of two result sets, every disagreement adjudicated by a float64 oracle.

The oracle intersects the ray with every triangle in float64 (Moller-Trumbore on the stored float32
vertices). A hit is *clear* when the hit point lies inside the triangle by more than the positional
uncertainty of float32 arithmetic at that place, and *possible* when it lies within that uncertainty
of the triangle (shared edges, vertices, grazing rays): results there are ties, not errors."""

import numpy as np

ULP32 = 2.0**-23
# positional uncertainty = UNCERTAINTY_ULPS float32 ulps of the largest coordinate involved
UNCERTAINTY_ULPS = 64.0


class Oracle:
    """float64 brute force over a scene's triangles."""

    def __init__(self, scene):
        tv = scene.tri_vertices.astype(np.float64)
        self.v0 = tv[:, 0]
        self.e1 = tv[:, 1] - tv[:, 0]
        self.e2 = tv[:, 2] - tv[:, 0]
        self.e3 = tv[:, 2] - tv[:, 1]
        n = np.cross(self.e1, self.e2)
        self.area2 = np.linalg.norm(n, axis=1)
        self.scale = np.abs(tv).max(axis=(1, 2))
        self.diag = scene.diagonal
        self.n_tris = len(tv)

    def evaluate(self, o, d, prims=None):
        """(t, margin, uncertainty) per triangle for one ray; margin = signed distance of the hit point
        to the nearest edge (world units, > 0 inside). prims restricts the triangles."""
        o = np.asarray(o, np.float64)
        d = np.asarray(d, np.float64)
        sl = slice(None) if prims is None else prims
        v0, e1, e2, e3 = self.v0[sl], self.e1[sl], self.e2[sl], self.e3[sl]
        p = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, p)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = o - v0
            u = np.einsum("ij,ij->i", s, p) * inv
            q = np.cross(s, e1)
            v = np.einsum("j,ij->i", d, q) * inv
            t = np.einsum("ij,ij->i", e2, q) * inv
            w = 1.0 - u - v
            a2 = self.area2[sl]
            # barycentric -> distance to the opposite edge: lambda_i * 2A / |edge_i|
            du = u * a2 / np.linalg.norm(e2, axis=1)  # weight of v1, opposite edge v0-v2
            dv = v * a2 / np.linalg.norm(e1, axis=1)  # weight of v2, opposite edge v0-v1
            dw = w * a2 / np.linalg.norm(e3, axis=1)  # weight of v0, opposite edge v1-v2
            margin = np.minimum(np.minimum(du, dv), dw)
        ok = np.isfinite(t) & np.isfinite(margin) & (det != 0.0)
        t = np.where(ok, t, np.nan)
        margin = np.where(ok, margin, -np.inf)
        hit_pos_scale = np.abs(o).max() + np.abs(np.nan_to_num(t)) * np.abs(d).max()
        unc = UNCERTAINTY_ULPS * ULP32 * np.maximum(self.scale[sl], hit_pos_scale)
        return t, margin, unc

    def judge(self, o, d, tmin, tmax, t_claim, prim_claim, any_hit, rel_tol, own_prim_only=False):
        """True when the claimed result (t, prim) is wrong beyond doubt for this ray.
        own_prim_only: only check that the claimed primitive is hit there (for same-t ties)."""
        dn = float(np.linalg.norm(d))
        if own_prim_only and 0 <= prim_claim < self.n_tris:
            t, margin, unc = self.evaluate(o, d, np.array([prim_claim]))
            tol = (rel_tol * self.diag + unc[0]) / dn
            ok = margin[0] > -unc[0] and t[0] >= tmin - tol and t[0] < tmax + tol and abs(t[0] - t_claim) <= tol
            return not ok
        t, margin, unc = self.evaluate(o, d)
        tol_t = (rel_tol * self.diag + unc) / dn  # per triangle
        clear = (margin > unc) & (t >= tmin + tol_t) & (t < tmax - tol_t)
        possible = (margin > -unc) & (t >= tmin - tol_t) & (t < tmax + tol_t)
        if prim_claim == -1:
            return bool(clear.any())
        if prim_claim == -2:  # occluded, face unknown (warp_mesh any-hit)
            return not bool(possible.any())
        if prim_claim < 0 or prim_claim >= self.n_tris:
            return True
        if not possible[prim_claim]:
            return True
        if any_hit:
            return False
        if abs(t[prim_claim] - t_claim) > tol_t[prim_claim]:
            return True
        closer = clear & (t < t_claim - tol_t)
        return bool(closer.any())


class Comparison:
    """Counts of disagreements between ``hits`` and ``ref`` and the oracle's verdicts on them."""

    def __init__(self, **kw):
        self.__dict__.update(kw)

    def as_dict(self):
        return {k: v for k, v in self.__dict__.items() if not k.endswith("_rays")}

    def __repr__(self):
        return "Comparison(" + ", ".join(f"{k}={v}" for k, v in self.as_dict().items()) + ")"


def compare(hits, ref, scene, origins, directions, tmin=0.0, tmax=np.inf, any_hit=False,
            rel_tol=1e-5, oracle_all=False, oracle=None):
    """Compares two Hits of the same rays. Disagreements: hit/miss, t beyond ``rel_tol`` x scene
    diagonal (in distance), and same-t different-prim (ties, not errors). With ``oracle_all`` every
    ray, not only the disagreeing ones, is judged (small scenes)."""
    o = np.asarray(origins, np.float64)
    d = np.asarray(directions, np.float64)
    n = len(o)
    t0 = np.broadcast_to(np.asarray(tmin, np.float64), (n,))
    t1 = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
    if len(hits.t) != n or len(ref.t) != n:
        raise ValueError("hits, ref and the rays must have the same length")
    hit_a = hits.prim != -1
    hit_b = ref.prim != -1
    dist_tol = rel_tol * scene.diagonal
    dn = np.linalg.norm(d, axis=1)
    dn[dn == 0] = 1.0
    with np.errstate(invalid="ignore"):
        dt = np.abs(hits.t.astype(np.float64) - ref.t.astype(np.float64)) * dn
    both = hit_a & hit_b
    if any_hit:
        t_diff = np.zeros(n, bool)
        prim_tie = np.zeros(n, bool)
    else:
        t_diff = both & (dt > dist_tol)
        prim_tie = both & ~t_diff & (hits.prim != ref.prim)
    hit_miss = hit_a != hit_b
    disagree = hit_miss | t_diff
    judge_idx = np.arange(n) if oracle_all else np.flatnonzero(disagree | prim_tie)
    ours_wrong = []
    ref_wrong = []
    if len(judge_idx):
        oracle = oracle or Oracle(scene)
        for i in judge_idx:
            tie_only = bool(prim_tie[i]) and not oracle_all
            if oracle.judge(o[i], d[i], t0[i], t1[i], hits.t[i], int(hits.prim[i]), any_hit, rel_tol, tie_only):
                ours_wrong.append(int(i))
            if oracle.judge(o[i], d[i], t0[i], t1[i], ref.t[i], int(ref.prim[i]), any_hit, rel_tol, tie_only):
                ref_wrong.append(int(i))
    max_dt = float(dt[both].max()) if both.any() and not any_hit else 0.0
    return Comparison(
        rays=int(n),
        hits=int(hit_a.sum()),
        ref_hits=int(hit_b.sum()),
        hit_miss=int(hit_miss.sum()),
        t_diff=int(t_diff.sum()),
        prim_ties=int(prim_tie.sum()),
        ours_wrong=len(ours_wrong),
        ref_wrong=len(ref_wrong),
        ambiguous=int(len(set(np.flatnonzero(disagree).tolist()) - set(ours_wrong) - set(ref_wrong))),
        max_abs_dt=max_dt,
        ours_wrong_rays=ours_wrong,
        ref_wrong_rays=ref_wrong,
        disagree_rays=np.flatnonzero(disagree).tolist(),
    )
