import os

import numpy as np
import pytest
import warp as wp

import warp_accel as wa

# Kinds judged by the hard-case suite; warp_mesh is the reference itself and is judged separately.
ALL_KINDS = wa.kinds()
STRUCTURE_KINDS = [k for k in ALL_KINDS if k not in ("warp_mesh",)]


def cuda_available():
    return wp.get_cuda_device_count() > 0


DEVICES = ["cpu"] + (["cuda:0"] if cuda_available() else [])

_build_cache = {}


def build_cached(scene, kind, device="cpu", **params):
    """Builds are deterministic; share them between tests of one session."""
    key = (id(scene), kind, device, tuple(sorted(params.items())))
    if key not in _build_cache:
        _build_cache[key] = (scene, wa.build(scene, kind, device=device, **params))
    return _build_cache[key][1]


def check_against(scene, kind, origins, directions, tmin=0.0, tmax=np.inf, any_hit=False, ref_kind="brute_force",
                  device="cpu", oracle_all=False, **params):
    """Traces with `kind` and the reference; returns the Comparison (oracle-adjudicated)."""
    accel = build_cached(scene, kind, device, **params)
    ref = build_cached(scene, ref_kind, device)
    hits = accel.trace(origins, directions, tmin, tmax, any_hit=any_hit)
    ref_hits = ref.trace(origins, directions, tmin, tmax, any_hit=any_hit)
    return wa.compare(hits, ref_hits, scene, origins, directions, tmin, tmax, any_hit=any_hit, oracle_all=oracle_all), hits


def shared_scene_paths():
    d = wa.scenes_dir()
    if not os.path.isdir(d):
        return []
    return sorted(os.path.join(d, f) for f in os.listdir(d) if f.endswith(".ply"))


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param
