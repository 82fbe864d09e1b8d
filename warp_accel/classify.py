"""Interior or object? How a scene is viewed (from inside or from outside) in the benchmark and the
command line: the shared scenes README's class where it names the scene, else one geometric rule."""

import os
import re

import numpy as np

import warp_accel as wa

CLASSIFY_BOX = (0.1, 0.9)
CLASSIFY_POINTS, CLASSIFY_DIRS = 256, 64
CLASSIFY_MIN_HIT_FRACTION = 0.5
INTERIOR_FRONT_FRACTION = 0.7


def shared_scene_classes(readme=None):
    """stem -> 'interior' | 'object' from the 'Scene classes for benchmarks' line of the shared scenes
    README (empty when there is no README or no such line)."""
    readme = readme or os.path.join(wa.scenes_dir(), "README.md")
    try:
        with open(readme, encoding="utf-8") as f:
            text = f.read()
    except OSError:
        return {}
    classes = {}
    for line in text.splitlines():
        if "scene classes for benchmarks" not in line.lower():
            continue
        body = line.split(":", 1)[1] if ":" in line else line
        for part in body.split(";"):
            low = re.sub(r"`[^`]*`", "", part).lower()
            if "interior" in low or "inside" in low:
                cls = "interior"
            elif "object" in low or "outside" in low:
                cls = "object"
            else:
                continue
            for name in re.findall(r"`([^`]+)`", part):
                classes[os.path.splitext(name.strip())[0]] = cls
    return classes


def _unit_dirs(rng, n):
    """n random unit vectors (float64)."""
    d = rng.normal(size=(n, 3))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-30)
    return d


def enclosure(scene, ref, seed=0):
    """(hit fraction, front-facing fraction of the hits) of random rays from random points of the
    central box. A hit is front-facing when the ray meets the triangle's front side (geometric normal
    cross(v1 - v0, v2 - v0) against the ray)."""
    rng = np.random.default_rng(seed)
    lo, hi = (b.astype(np.float64) for b in scene.bounds)
    pts = lo + (hi - lo) * rng.uniform(*CLASSIFY_BOX, size=(CLASSIFY_POINTS, 3))
    o = np.repeat(pts, CLASSIFY_DIRS, axis=0).astype(np.float32)
    d = _unit_dirs(rng, len(o)).astype(np.float32)
    prim = ref.trace(o, d).prim
    hit = prim >= 0
    if not hit.any():
        return 0.0, 0.0
    tv = scene.tri_vertices[prim[hit]].astype(np.float64)
    n = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
    return float(hit.mean()), float(np.mean(np.einsum("ij,ij->i", n, d[hit].astype(np.float64)) < 0.0))


def classify(scene, ref):
    """{'class', 'source', 'rule_*'}: the README's class for a shared scene, else the geometric rule's
    (computed, and reported, for every scene): interior when at least CLASSIFY_MIN_HIT_FRACTION of
    the rays hit and at least INTERIOR_FRONT_FRACTION of the hits see front faces. From inside a room
    one sees the faces modelled to be seen; from inside a closed object, its back faces; a mesh
    without consistent winding gives about half and is an object."""
    frac, front = enclosure(scene, ref)
    rule = "interior" if frac >= CLASSIFY_MIN_HIT_FRACTION and front >= INTERIOR_FRONT_FRACTION else "object"
    known = shared_scene_classes().get(os.path.splitext(scene.name)[0])
    return {"class": known or rule, "source": "shared scenes README" if known else "geometric rule",
            "rule_hit_fraction": frac, "rule_front_fraction": front, "rule_class": rule}


# ---------------------------------------------------------------------- views
