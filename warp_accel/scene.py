"""Scene: validated triangle soup (vertices + faces) and its device copies; load_scene via trimesh."""

from __future__ import annotations

import os

import numpy as np
import warp as wp


def _as_numpy(x, name):
    if isinstance(x, wp.array):
        return x.numpy()
    if isinstance(x, np.ndarray):
        return x
    if isinstance(x, (list, tuple)):
        return np.asarray(x)
    raise TypeError(f"{name} must be a numpy array, a warp array or a nested list, got {type(x).__name__}")


class Scene:
    """Triangles as ``vertices`` (V,3) float32 and ``faces`` (F,3) int32, checked on construction.

    Degenerate (zero-area) triangles are kept: every structure must tolerate them."""

    def __init__(self, vertices, faces, name: str = "scene"):
        v = _as_numpy(vertices, "vertices")
        f = _as_numpy(faces, "faces")
        if v.dtype.kind != "f":
            raise TypeError(f"vertices must be floating point, got dtype {v.dtype}")
        if f.dtype.kind not in "iu":
            raise TypeError(f"faces must be integers, got dtype {f.dtype}")
        if v.ndim == 1 and v.size % 3 == 0 and v.dtype.kind == "f" and isinstance(vertices, wp.array):
            v = v.reshape(-1, 3)
        if f.ndim == 1 and f.size % 3 == 0:
            f = f.reshape(-1, 3)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
        if f.shape[0] == 0 or v.shape[0] == 0:
            raise ValueError("empty scene: at least one vertex and one triangle are needed")
        if not np.all(np.isfinite(v)):
            bad = int(np.argwhere(~np.isfinite(v).all(axis=1))[0, 0])
            raise ValueError(f"vertices contain NaN or inf (first at vertex {bad})")
        if f.min() < 0:
            raise ValueError(f"faces contain negative index {int(f.min())}")
        if f.max() >= v.shape[0]:
            raise ValueError(f"faces index vertex {int(f.max())} but there are only {v.shape[0]} vertices")
        if np.abs(v).max() > np.finfo(np.float32).max:
            raise ValueError("vertices overflow float32")
        v32 = v.astype(np.float32)
        if f.shape[0] * 3 >= 2**31:
            raise ValueError("too many triangles for int32 indices")
        self.name = name
        self.vertices = np.ascontiguousarray(v32)
        self.faces = np.ascontiguousarray(f.astype(np.int32))
        self._device_cache = {}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_device_cache"] = {}  # device copies are made again on demand
        return state

    @property
    def num_triangles(self) -> int:
        return int(self.faces.shape[0])

    @property
    def tri_vertices(self) -> np.ndarray:
        """(F, 3, 3) float32: the three corners of every triangle."""
        return self.vertices[self.faces]

    @property
    def bounds(self):
        used = self.vertices[np.unique(self.faces)]
        return used.min(axis=0), used.max(axis=0)

    @property
    def diagonal(self) -> float:
        lo, hi = self.bounds
        return float(np.linalg.norm(hi.astype(np.float64) - lo))

    def tri_verts_array(self, device) -> wp.array:
        """Device array of 3F vec3 (v0, v1, v2 per triangle), shared by the structures on that device."""
        key = ("tri", str(wp.get_device(device)))
        if key not in self._device_cache:
            flat = self.tri_vertices.reshape(-1, 3)
            self._device_cache[key] = wp.array(flat, dtype=wp.vec3, device=device)
        return self._device_cache[key]

    def points_array(self, device) -> wp.array:
        key = ("pts", str(wp.get_device(device)))
        if key not in self._device_cache:
            self._device_cache[key] = wp.array(self.vertices, dtype=wp.vec3, device=device)
        return self._device_cache[key]

    def indices_array(self, device) -> wp.array:
        key = ("idx", str(wp.get_device(device)))
        if key not in self._device_cache:
            self._device_cache[key] = wp.array(self.faces.reshape(-1), dtype=wp.int32, device=device)
        return self._device_cache[key]

    def transformed(self, scale: float = 1.0, offset=(0.0, 0.0, 0.0)) -> "Scene":
        v = self.vertices.astype(np.float64) * scale + np.asarray(offset, dtype=np.float64)
        return Scene(v.astype(np.float32), self.faces, name=f"{self.name}*{scale}+{tuple(offset)}")

    def __repr__(self):
        return f"Scene({self.name!r}, {self.num_triangles} triangles, {self.vertices.shape[0]} vertices)"


def load_scene(path, name: str | None = None) -> Scene:
    """Loads OBJ, PLY, GLB/GLTF, STL, OFF via trimesh; multi-mesh files are concatenated
    (with their scene-graph transforms applied)."""
    import trimesh

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(path)
    loaded = trimesh.load(path, process=False)
    if isinstance(loaded, trimesh.Scene):
        meshes = loaded.dump()
        meshes = [m for m in meshes if isinstance(m, trimesh.Trimesh) and len(m.faces)]
        if not meshes:
            raise ValueError(f"{path}: no triangle meshes in file")
        mesh = trimesh.util.concatenate(meshes)
    elif isinstance(loaded, trimesh.Trimesh):
        mesh = loaded
    else:
        raise ValueError(f"{path}: not a triangle mesh ({type(loaded).__name__})")
    return Scene(np.asarray(mesh.vertices), np.asarray(mesh.faces), name=name or os.path.basename(path))


def scenes_dir() -> str:
    """Directory of the third-party test meshes: $WARP_ACCEL_SCENES or ../shared/scenes beside the repo."""
    env = os.environ.get("WARP_ACCEL_SCENES")
    if env:
        return env
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return os.path.normpath(os.path.join(repo, "..", "shared", "scenes"))
