"""Every structure against wp.Mesh on camera and diffuse rays of every mesh in the shared scenes
directory ($WARP_ACCEL_SCENES, default ../shared/scenes). Disagreements must be warp_mesh's fault
(oracle-confirmed) or ties; they are printed."""

import os

import numpy as np
import pytest

import warp_accel as wa
from warp_accel import rays as R

from conftest import STRUCTURE_KINDS, shared_scene_paths

PATHS = shared_scene_paths()
# (kind, parameters): every structure at its defaults, plus the variants the issues name
CASES = [(k, {}) for k in STRUCTURE_KINDS if k != "brute_force"]
CASES += [("irregular_grid", {"expansion_subset_only": False}), ("kdtree", {"traversal": "restart"})]
CASES += [("bvh", {"bounding_volume": bv}) for bv in ("sphere", "dop14", "obb")]  # issue 14 item 5
INTERIORS = ("sponza", "bathroom", "kitchen")
WIDTH, HEIGHT = 64, 48

_cache = {}


def test_shared_scenes_present():
    """CI has the shared scenes; a missing directory must fail loudly, not skip every case."""
    assert PATHS, f"no .ply files found in {wa.scenes_dir()} (set WARP_ACCEL_SCENES)"


def scene_rays(path):
    if path not in _cache:
        scene = wa.load_scene(path)
        inside = any(h in os.path.basename(path) for h in INTERIORS)
        o, d = R.camera_rays(scene, WIDTH, HEIGHT, inside=inside)
        ref = wa.build(scene, "warp_mesh")
        h = ref.trace(o, d)
        do, dd, _ = R.diffuse_rays(scene, h, o, d, seed=3)
        sets = {"camera": (o, d), "diffuse": (do, dd)}
        ref_hits = {k: ref.trace(*v) for k, v in sets.items()}
        _cache[path] = (scene, sets, ref_hits, wa.Oracle(scene))
    return _cache[path]


@pytest.mark.parametrize("path", PATHS, ids=[os.path.basename(p) for p in PATHS])
@pytest.mark.parametrize("kind,params", CASES, ids=[k + "".join(f"-{v}" for v in p.values()) for k, p in CASES])
def test_agrees_with_warp_mesh(kind, params, path, record_property):
    scene, sets, ref_hits, oracle = scene_rays(path)
    accel = wa.build(scene, kind, **params)
    for name, (o, d) in sets.items():
        hits = accel.trace(o, d)
        cmp = wa.compare(hits, ref_hits[name], scene, o, d, oracle=oracle)
        record_property(f"{name}_compare", cmp.as_dict())
        if cmp.ref_wrong:
            print(f"{os.path.basename(path)} {name}: warp_mesh wrong on rays {cmp.ref_wrong_rays}")
        assert cmp.ours_wrong == 0, f"{kind} wrong on {name} rays {cmp.ours_wrong_rays[:10]}: {cmp}"
        assert (hits.prim >= 0).sum() > 0.3 * len(o) or (ref_hits[name].prim >= 0).sum() < 0.3 * len(o)
