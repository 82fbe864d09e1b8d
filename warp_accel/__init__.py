"""warp-accel: ray-tracing acceleration structures as NVIDIA Warp kernels.

    import warp_accel as wa
    scene = wa.load_scene("x.ply")
    accel = wa.build(scene, "uniform_grid", device="cpu")
    hits = accel.trace(origins, directions)
"""

# Importing changes no Warp setting (log level, quiet mode, initialisation): those are the
# application's. Warp initialises itself on first use.

from .accel import Accel, Hits, build, kinds, load, register  # noqa: E402
from .scene import Scene, load_scene, scenes_dir  # noqa: E402
from .compare import Comparison, Oracle, compare  # noqa: E402
from .instances import InstanceHits, Instances, build_instances  # noqa: E402

from . import brute_force as _brute_force  # noqa: E402,F401
from . import warp_mesh as _warp_mesh  # noqa: E402,F401

for _name in ("uniform_grid", "hashed_grid", "hierarchical_grid", "two_level_grid", "irregular_grid", "octree", "bvh", "kdtree",
              "bih"):
    try:
        __import__(f"{__name__}.{_name}")
    except ModuleNotFoundError as _e:  # a structure not written yet
        if _e.name != f"{__name__}.{_name}":
            raise

__all__ = ["Accel", "Comparison", "Hits", "InstanceHits", "Instances", "build_instances", "Oracle", "Scene", "build", "compare", "kinds", "load", "load_scene", "register", "scenes_dir"]
