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

    def __init__(self, vertices, faces, name: str = "scene", mesh_ids=None, mesh_names=None):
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
        if mesh_ids is None:
            ids = np.zeros(f.shape[0], np.int32)
        else:
            ids = np.asarray(mesh_ids)
            if ids.shape != (f.shape[0],) or ids.dtype.kind not in "iu":
                raise ValueError(f"mesh_ids must be {f.shape[0]} integers (one per triangle), got {ids.shape} {ids.dtype}")
            if ids.min() < 0:
                raise ValueError("mesh_ids must be >= 0")
        # per-triangle mesh id (hits.geom_id) and the name of each mesh
        self.mesh_ids = np.ascontiguousarray(ids, dtype=np.int32)
        n_meshes = int(self.mesh_ids.max()) + 1
        names = list(mesh_names) if mesh_names is not None else [name] if n_meshes == 1 else \
            [f"mesh{i}" for i in range(n_meshes)]
        if len(names) < n_meshes:
            raise ValueError(f"{n_meshes} mesh ids but only {len(names)} mesh_names")
        self.mesh_names = [str(x) for x in names]
        self._device_cache = {}

    @classmethod
    def from_meshes(cls, meshes, name: str = "scene", names=None) -> "Scene":
        """One scene from several (vertices, faces) pairs; triangle k of mesh i gets mesh id i."""
        meshes = list(meshes)
        if not meshes:
            raise ValueError("from_meshes: no meshes")
        vs, fs, ids, base = [], [], [], 0
        for i, (v, f) in enumerate(meshes):
            v = _as_numpy(v, f"mesh {i} vertices")
            f = _as_numpy(f, f"mesh {i} faces")
            if f.dtype.kind not in "iu":
                raise TypeError(f"mesh {i}: faces must be integers, got dtype {f.dtype}")
            f = f.reshape(-1, 3)
            if len(f) and (f.min() < 0 or f.max() >= len(v)):
                raise ValueError(f"mesh {i}: face indices out of range for {len(v)} vertices")
            vs.append(np.asarray(v, np.float64).reshape(-1, 3))
            fs.append(f.astype(np.int64) + base)
            ids.append(np.full(len(f), i, np.int32))
            base += len(vs[-1])
        return cls(np.concatenate(vs), np.concatenate(fs), name=name, mesh_ids=np.concatenate(ids),
                   mesh_names=names or [f"mesh{i}" for i in range(len(meshes))])

    @classmethod
    def from_trimesh(cls, obj, name: str | None = None) -> "Scene":
        """From a trimesh.Trimesh, or a trimesh.Scene (scene-graph transforms applied; one mesh id per
        node, named after the node)."""
        import trimesh

        if isinstance(obj, trimesh.Trimesh):
            if len(obj.faces) == 0:
                raise ValueError("from_trimesh: the mesh has no triangles")
            return cls(np.asarray(obj.vertices), np.asarray(obj.faces), name=name or "trimesh")
        if isinstance(obj, trimesh.Scene):
            meshes, names = [], []
            for node in obj.graph.nodes_geometry:
                transform, geom_name = obj.graph[node]
                g = obj.geometry[geom_name]
                if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
                    continue
                v = trimesh.transformations.transform_points(np.asarray(g.vertices, np.float64), transform)
                meshes.append((v, np.asarray(g.faces)))
                names.append(str(node))
            if not meshes:
                raise ValueError("from_trimesh: the scene has no triangle meshes")
            return cls.from_meshes(meshes, name=name or "trimesh_scene", names=names)
        raise TypeError(f"from_trimesh needs a trimesh.Trimesh or trimesh.Scene, got {type(obj).__name__}")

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

    def mesh_ids_array(self, device) -> wp.array:
        key = ("ids", str(wp.get_device(device)))
        if key not in self._device_cache:
            self._device_cache[key] = wp.array(self.mesh_ids, dtype=wp.int32, device=device)
        return self._device_cache[key]

    def with_vertices(self, vertices) -> "Scene":
        """The same triangles (faces, mesh ids, names) on moved vertices: the input of refit/update.
        The vertex count must not change (a topology change needs a new Scene and a new build)."""
        v = _as_numpy(vertices, "vertices")
        if v.dtype.kind != "f":
            raise TypeError(f"vertices must be floating point, got dtype {v.dtype}")
        if v.ndim == 1 and v.size == self.vertices.size:
            v = v.reshape(-1, 3)
        if v.shape != self.vertices.shape:
            raise ValueError(f"vertices must have the scene's shape {self.vertices.shape} (same vertex count: the "
                             f"topology is kept), got {v.shape}; build a new Scene for new topology")
        if not np.all(np.isfinite(v)):
            bad = int(np.argwhere(~np.isfinite(v).all(axis=1))[0, 0])
            raise ValueError(f"vertices contain NaN or inf (first at vertex {bad})")
        if np.abs(v).max() > np.finfo(np.float32).max:
            raise ValueError("vertices overflow float32")
        out = object.__new__(Scene)
        out.__dict__.update(self.__dict__)
        out.vertices = np.ascontiguousarray(v, dtype=np.float32)
        # device copies of the faces and mesh ids stay valid; those of the vertices do not
        out._device_cache = {k: a for k, a in self._device_cache.items() if k[0] in ("idx", "ids")}
        return out

    def transformed(self, scale: float = 1.0, offset=(0.0, 0.0, 0.0)) -> "Scene":
        v = self.vertices.astype(np.float64) * scale + np.asarray(offset, dtype=np.float64)
        return Scene(v.astype(np.float32), self.faces, name=f"{self.name}*{scale}+{tuple(offset)}",
                     mesh_ids=self.mesh_ids, mesh_names=self.mesh_names)

    def __repr__(self):
        return f"Scene({self.name!r}, {self.num_triangles} triangles, {self.vertices.shape[0]} vertices)"


def load_scene(path, name: str | None = None) -> Scene:
    """Loads OBJ, PLY, GLB/GLTF, STL, OFF via trimesh. Files with several meshes (glTF nodes, OBJ
    objects/groups) keep them apart as mesh ids (``scene.mesh_ids``, ``scene.mesh_names``), with their
    scene-graph transforms applied."""
    import trimesh

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(path)
    label = name or os.path.basename(path)
    try:
        if path.lower().endswith(".obj"):  # objects and groups become meshes
            loaded = trimesh.load_scene(path, process=False, split_objects=True, split_groups=True,
                                        group_material=False)
        else:
            loaded = trimesh.load_scene(path, process=False)
    except Exception as e:  # trimesh raises many kinds for corrupt files
        raise ValueError(f"{path}: cannot read the mesh file ({type(e).__name__}: {e})") from e
    if isinstance(loaded, trimesh.Scene):
        try:
            return Scene.from_trimesh(loaded, name=label)
        except ValueError:
            raise ValueError(f"{path}: no triangle meshes in file") from None
    if isinstance(loaded, trimesh.Trimesh):
        if len(loaded.faces) == 0:
            raise ValueError(f"{path}: the mesh has no triangles")
        return Scene(np.asarray(loaded.vertices), np.asarray(loaded.faces), name=label)
    raise ValueError(f"{path}: not a triangle mesh ({type(loaded).__name__})")


def scenes_dir() -> str:
    """Directory of the third-party test meshes: $WARP_ACCEL_SCENES or ../shared/scenes beside the repo."""
    env = os.environ.get("WARP_ACCEL_SCENES")
    if env:
        return env
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return os.path.normpath(os.path.join(repo, "..", "shared", "scenes"))
