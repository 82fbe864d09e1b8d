"""The command line: python -m warp_accel info / render / bench on a shared mesh (or, where the shared
meshes are absent, on a procedural scene written to a PLY file), and clear errors for bad files."""

import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

import warp_accel as wa
from warp_accel.scenes.procedural import make_scene

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(*args):
    return subprocess.run([sys.executable, "-m", "warp_accel", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=600)


@pytest.fixture(scope="module")
def mesh_path(tmp_path_factory):
    shared = os.path.join(wa.scenes_dir(), "cornell_box_original.ply")
    if os.path.exists(shared):
        return shared
    s = make_scene("room")
    p = tmp_path_factory.mktemp("mesh") / "room.ply"
    trimesh.Trimesh(s.vertices, s.faces, process=False).export(p)
    return str(p)


def test_info(mesh_path):
    r = run("info", mesh_path)
    assert r.returncode == 0, r.stderr
    n = wa.load_scene(mesh_path).num_triangles
    assert f"triangles   {n}" in r.stdout and "suggested" in r.stdout and "class" in r.stdout


def test_render(mesh_path, tmp_path):
    out = tmp_path / "pic.png"
    r = run("render", mesh_path, "--kind", "uniform_grid", "--out", str(out), "--width", "64", "--height", "48")
    assert r.returncode == 0, r.stderr
    from PIL import Image

    img = np.asarray(Image.open(out))
    assert img.shape[1] == 128 and img.std() > 0  # shaded view beside the heatmap, not blank


def test_bench(mesh_path, tmp_path):
    r = run("bench", mesh_path, "--quick", "--kinds", "warp_mesh", "bvh", "--out", str(tmp_path / "b"))
    assert r.returncode == 0, r.stderr[-2000:]
    md = open(tmp_path / "b" / "results.md").read()
    assert "bvh" in md


def test_bad_files(tmp_path):
    r = run("info", str(tmp_path / "missing.ply"))
    assert r.returncode != 0 and "no such file" in r.stderr
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n")
    r = run("render", str(bad))
    assert r.returncode != 0 and "bad.ply" in r.stderr and "Traceback" not in r.stderr
    r = run("render", str(bad), "--kind", "nope")
    assert r.returncode != 0
