"""The multi-view benchmark protocol (bench/benchmark.py) in its quickest form: JSON fields, seeded and
deterministic views that differ from each other, scene classes, the Embree peer row (or its note), and
a Markdown that starts with the command line. Timings are not checked (a shared CPU is noisy)."""

import json
import math
import os
import sys

import numpy as np
import pytest

import warp_accel as wa
from warp_accel.scenes.procedural import make_scene

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench")
sys.path.insert(0, BENCH)

import benchmark as B  # noqa: E402
import peers  # noqa: E402

KINDS = ["bvh", "uniform_grid"]
ARGS = ["--quick", "--views", "2", "--width", "24", "--height", "16", "--repeats", "1", "--kinds", *KINDS]
NUM = (int, float)


def tiny_object():
    s = make_scene("sphere", subdivisions=2)
    s.name = "tiny_sphere"
    return s


def tiny_room():
    s = make_scene("room", n_boxes=2, n_spheres=1, sphere_subdivisions=1)
    s.name = "tiny_room"
    return s


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    B.main(ARGS + ["--out", str(out)], scenes=[tiny_object(), tiny_room()])
    with open(out / "results.json") as f:
        data = json.load(f)
    return data, (out / "results.md").read_text()


def _check(d, spec, where):
    for key, typ in spec.items():
        assert key in d, f"{where}: missing {key!r}"
        assert isinstance(d[key], typ), f"{where}.{key}: {type(d[key]).__name__} is not {typ}"


def test_meta(run):
    data, _ = run
    import warp as wp

    m = data["meta"]
    _check(m, {"command": str, "device": str, "cpu": str, "warp": str, "commit": (str, type(None)), "date": str,
               "threads_all": int, "protocol": dict, "embree": dict}, "meta")
    assert m["warp"] == wp.config.version
    assert m["command"].startswith("python bench/benchmark.py --quick")
    p = m["protocol"]
    assert p["views"] == 2 and p["width"] == 24 and p["height"] == 16 and p["repeats"] == 1
    _check(m["embree"], {"available": bool, "note": str}, "meta.embree")


def test_scenes_views_and_classes(run):
    data, _ = run
    by = {sc["scene"]: sc for sc in data["scenes"]}
    assert by["tiny_sphere"]["class"] == "object" and by["tiny_sphere"]["source"] == "geometric rule"
    assert by["tiny_room"]["class"] == "interior"
    for sc in data["scenes"]:
        _check(sc, {"triangles": int, "rule_hit_fraction": float, "rule_front_fraction": float, "views": list,
                    "rows": list, "summary": dict, "threads_all": int}, sc["scene"])
        assert len(sc["views"]) == 2
        v0, v1 = sc["views"]
        assert v0["seed"] != v1["seed"]
        assert not np.allclose(v0["eye"], v1["eye"]) or not np.allclose(v0["target"], v1["target"])
        for v in sc["views"]:
            assert v["rays"]["primary"] == 24 * 16
            assert v["kind"] == ("inside" if sc["class"] == "interior" else "orbit")


def test_rows(run):
    data, _ = run
    for sc in data["scenes"]:
        th = sc["threads_all"]
        kinds = [r["kind"] for r in sc["rows"]]
        assert kinds.count("warp_mesh") == 2  # correctness reference and speed reference
        assert set(KINDS) <= set(kinds)
        assert ("embree" in kinds) == data["meta"]["embree"]["available"]
        roles = {r.get("role") for r in sc["rows"]}
        assert {"speed reference", "correctness reference"} <= roles
        for r in sc["rows"]:
            assert "error" not in r, r.get("error")
            _check(r, {"kind": str, "variant": str, "build_seconds": float, "rays": dict}, r["kind"])
            if r["kind"] != "embree":
                assert isinstance(r["memory_bytes"], int) and r["memory_bytes"] > 0
            assert set(r["rays"]) == set(B.RAY_TYPES)
            for name, e in r["rays"].items():
                where = f"{sc['scene']}.{r['kind']}.{name}"
                _check(e, {"n": int, "mrays_1t": float, "ratio_1t": float, "ratio_worst_1t": float,
                           "ns_per_ray_1t": float, "visits_per_ray": NUM, "tests_per_ray": NUM, "views": list,
                           "compare": dict}, where)
                assert e["ratio_worst_1t"] <= e["ratio_1t"] * (1 + 1e-9)
                assert len(e["views"]) == 2
                if r["kind"] != "embree" and th > 1:
                    _check(e, {f"mrays_{th}t": float, f"ratio_{th}t": float}, where)
                if r["kind"] in KINDS:  # our structures count visits and tests
                    assert e["visits_per_ray"] + e["tests_per_ray"] > 0
                    assert isinstance(e["ns_per_visit"], float) and e["ns_per_visit"] > 0
                    assert math.isclose(e["ns_per_visit"], e["ns_per_ray_1t"] / (e["visits_per_ray"] + e["tests_per_ray"]))
                if r.get("role") == "speed reference":
                    assert all(math.isclose(v["ratio_1t"], 1.0) for v in e["views"] if v["n"])
                assert e["compare"]["ours_wrong"] == 0, (where, e["compare"])


def test_summary_and_targets(run):
    data, md = run
    for sc in data["scenes"]:
        rows = sc["summary"]["rows"]
        assert {s["kind"] for s in rows} >= set(KINDS)
        for s in rows:
            for name in B.RAY_TYPES:
                _check(s[name], {"ratio": float, "worst": float}, f"summary.{s['kind']}.{name}")
    t = data["targets"]
    _check(t, {"per_scene": dict, "summary": dict, "vs_embree": dict, "excluded": list}, "targets")
    assert not t["per_scene"]  # both scenes are below the 10K-triangle scope
    assert {e["scene"] for e in t["excluded"]} == {"tiny_sphere", "tiny_room"}
    # the Markdown: command line first, then the summary, the targets and one table per scene
    lines = md.splitlines()
    assert lines[0] == "```" and lines[1] == data["meta"]["command"]
    assert "**Summary**" in md and "**Targets of issue 10" in md
    for sc in data["scenes"]:
        assert f"**{sc['scene']}**" in md
    if not data["meta"]["embree"]["available"]:
        assert "Embree row omitted" in md


def test_targets_evaluate_on_synthetic_rows():
    """The targets table on hand-made rows (no timing): met / missed with the figures."""

    def row(kind, secs, build=1.0, vis=10, tests=10):
        views = [{"n": 100, "seconds_1t": s, "visits_sum": vis * 100, "tests_sum": tests * 100, "hit_rays": 50}
                 for s in secs]
        per = {n: [dict(v) for v in views] for n in B.RAY_TYPES}
        return {"kind": kind, "variant": "default", "build_seconds": build, "_per": per}

    rows = [row("warp_mesh", [1.0, 1.0]), row("irregular_grid", [0.5, 0.8], build=2.0),
            row("two_level_grid", [1.0, 1.0], vis=20), row("bvh", [0.6, 0.6], build=1.2),
            row("kdtree", [1.2, 1.0], build=4.0)]
    ref = rows[0]["_per"]
    for r in rows:
        r["rays"] = B.aggregate(r.pop("_per"), ref, [1])
    sc = {"scene": "synthetic", "triangles": 400_000, "threads_all": 1, "rows": rows}
    sc["summary"] = B.summarize_scene(sc)
    t = B.evaluate_targets({"scenes": [sc]})["per_scene"]["synthetic"]
    irr = math.sqrt(2.0 * 1.25)
    assert math.isclose(t["irregular_primary"]["value"], irr) and t["irregular_primary"]["met"]
    assert t["fastest_primary"]["figure"].startswith("bvh ") and t["fastest_primary"]["met"]
    assert t["irregular_vs_two_level"]["met"]  # two-level time 1.0 vs irregular 0.5 / 0.8
    assert not t["kdtree"]["met"]  # geomean of 1/1.2 and 1/1.0 < 1.0
    assert t["builds"]["met"] is False and "kd 4x" in t["builds"]["figure"]
    assert t["bvh_any"]["met"]


def test_views_deterministic_and_distinct():
    scene = tiny_object()
    ref = wa.build(scene, "warp_mesh")
    a = B.make_views(scene, "object", 2, 7, 16, 12, "cpu", ref)
    b = B.make_views(scene, "object", 2, 7, 16, 12, "cpu", ref)
    c = B.make_views(scene, "object", 2, 8, 16, 12, "cpu", ref)
    for va, vb in zip(a, b):
        for name in B.RAY_TYPES:
            assert np.array_equal(va.sets[name].o_np, vb.sets[name].o_np)
            assert np.array_equal(va.sets[name].d_np, vb.sets[name].d_np)
    assert not np.array_equal(a[0].sets["primary"].d_np, a[1].sets["primary"].d_np)
    assert not np.array_equal(a[0].sets["primary"].d_np, c[0].sets["primary"].d_np)
    room = tiny_room()
    rref = wa.build(room, "warp_mesh")
    r1 = B.make_views(room, "interior", 2, 0, 16, 12, "cpu", rref)
    r2 = B.make_views(room, "interior", 2, 0, 16, 12, "cpu", rref)
    assert np.array_equal(r1[1].sets["diffuse"].d_np, r2[1].sets["diffuse"].d_np)
    lo, hi = room.bounds
    for v in r1:  # interior eyes inside the box
        assert np.all(np.asarray(v.meta["eye"]) >= lo) and np.all(np.asarray(v.meta["eye"]) <= hi)


def test_shared_readme_classes(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\n- Scene classes for benchmarks: interiors `a_room`, `b_hall` (view from inside); "
                      "objects `bunny`, `teapot` (view from outside); `box_original` (inside).\n")
    assert B.shared_scene_classes(str(readme)) == {"a_room": "interior", "b_hall": "interior", "bunny": "object",
                                                   "teapot": "object", "box_original": "interior"}
    assert B.shared_scene_classes(str(tmp_path / "missing.md")) == {}


def test_no_embree_is_a_note_not_an_error(tmp_path, monkeypatch):
    monkeypatch.setattr(peers, "embree_status", lambda: (False, None, "embreex not importable (test)"))
    res = B.main(["--quick", "--views", "2", "--width", "8", "--height", "8", "--repeats", "1", "--kinds", "bvh",
                  "--out", str(tmp_path)], scenes=[tiny_object()])
    assert res["meta"]["embree"]["available"] is False
    assert all(r["kind"] != "embree" for r in res["scenes"][0]["rows"])
    assert "Embree row omitted: embreex not importable (test)" in (tmp_path / "results.md").read_text()


def test_embree_hits_follow_our_conventions():
    """embreex is in the test extra: its absence is a failure here, not a skip."""
    assert peers.embree_status()[0], "embreex not installed (pip install -e '.[test]')"
    scene = tiny_object()
    ref = wa.build(scene, "warp_mesh")
    views = B.make_views(scene, "object", 1, 0, 16, 12, "cpu", ref)
    emb = B.PeerTracer(peers.EmbreeTracer(scene))
    for name in B.RAY_TYPES:
        rs = views[0].sets[name]
        emb.run(rs, emb.prepare(rs, 1), 1)
        h = emb.hits(rs)
        r = views[0].refs[name]
        assert np.array_equal(h.prim != -1, r.prim != -1)
        if not rs.any_hit:
            hit = h.prim >= 0
            assert np.all(np.isinf(h.t[~hit]))
            assert np.allclose(h.t[hit], r.t[hit], rtol=1e-4, atol=1e-6)


def test_hash_probes_table():
    """bench/hash_probes.py: both hashes on the same cells, every lookup within its cap, the table
    carrying both rows."""
    import hash_probes

    scene = make_scene("sphere", subdivisions=2)
    rows = hash_probes.probe_rows(scene)
    assert [r["hash"] for r in rows] == list(hash_probes.HASHES)
    assert rows[0]["cells"] == rows[1]["cells"] and rows[0]["found"] == rows[1]["found"] > 0
    assert all(r["capped"] == 0 and r["found_mean"] >= 1.0 for r in rows)
    md = hash_probes.markdown("python bench/hash_probes.py --scenes sphere", [("sphere", scene.num_triangles, rows)])
    assert md.count("| sphere |") == 2
