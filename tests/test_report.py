"""The report (bench/report.py) on its tiny preset: JSON schema, and every number of the Markdown summary
comes from the JSON (the summary is regenerated from the file and must match byte for byte)."""

import json
import math
import os
import re
import sys

import pytest

import warp_accel as wa

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench")
sys.path.insert(0, BENCH)

import report  # noqa: E402
import dynamic  # noqa: E402

NUM = (int, float)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    report.main(["--tiny", "--out", str(out)])
    with open(out / "report.json") as f:
        data = json.load(f)
    md = (out / "summary.md").read_text()
    return out, data, md


def _check(d, spec, where):
    for key, typ in spec.items():
        assert key in d, f"{where}: missing {key!r}"
        assert isinstance(d[key], typ), f"{where}.{key}: {type(d[key]).__name__} is not {typ}"


def test_meta(run):
    _, data, _ = run
    for key in ("meta", "scenes", "rows", "tradeoffs", "sweeps", "dynamic", "images"):
        assert key in data
    _check(data["meta"], {"schema": int, "preset": str, "device": str, "device_name": str, "warp": str,
                          "commit": (str, type(None)), "python": str, "date": str, "resolution": list,
                          "repeats": int, "build_repeats": int, "threads_all": int, "kinds": list,
                          "elapsed_seconds": NUM}, "meta")
    assert data["meta"]["preset"] == "tiny"
    assert data["meta"]["kinds"] == wa.kinds()
    import warp as wp

    assert data["meta"]["warp"] == wp.config.version


def test_rows(run):
    out, data, _ = run
    th = data["meta"]["threads_all"]
    modes = {1, th}
    assert data["scenes"]
    for sc in data["scenes"]:
        _check(sc, {"scene": str, "triangles": int, "resolution": list}, "scene")
        if sc["png"]:
            assert (out / sc["png"]).exists()
        rows = [r for r in data["rows"] if r["scene"] == sc["scene"]]
        # every registered kind is there (a failed build is a row too)
        assert {r["kind"] for r in rows} >= set(wa.kinds()) - ({"brute_force"} if sc["triangles"] > 3000 else set())
    for r in data["rows"]:
        _check(r, {"scene": str, "kind": str, "variant": str}, "row")
        if "error" in r:
            _check(r, {"error": str, "error_short": str}, "failed row")
            continue
        _check(r, {"build_seconds": float, "memory_bytes": int, "memory_mib": float, "rays": dict,
                   "pass_seconds": (dict, type(None))}, "row")
        assert r["build_seconds"] >= 0 and r["memory_bytes"] > 0
        assert math.isclose(r["memory_mib"], r["memory_bytes"] / 2**20)
        assert set(r["rays"]) == {"primary", "shadow", "diffuse"}
        ref = r["kind"] == "warp_mesh" and r["variant"] == "default"
        for name, e in r["rays"].items():
            _check(e, {"n": int, "mean_cost": float, "hit_rays": int}, f"{r['kind']}.{name}")
            for t in modes:
                _check(e, {f"mrays_{t}t": float, f"ratio_{t}t": float}, f"{r['kind']}.{name}")
                assert e[f"mrays_{t}t"] > 0
            if ref:
                assert "compare" not in e and all(e[f"ratio_{t}t"] == 1.0 for t in modes)
            else:
                _check(e["compare"], {"rays": int, "hit_miss": int, "t_diff": int, "ours_wrong": int,
                                      "ref_wrong": int, "max_abs_dt": float}, "compare")
                assert e["compare"]["rays"] == e["n"]
        if ref:
            assert r["disagreements"] is None
        else:
            cmps = [e["compare"] for e in r["rays"].values()]
            assert r["disagreements"] == sum(c["hit_miss"] + c["t_diff"] for c in cmps)
            assert r["ours_wrong"] == sum(c["ours_wrong"] for c in cmps)
            assert r["ours_wrong"] <= r["disagreements"] + sum(c["prim_ties"] for c in cmps)
        if r["pass_seconds"]:
            assert all(isinstance(v, NUM) and v >= 0 for v in r["pass_seconds"].values())


def test_tradeoffs(run):
    _, data, _ = run
    t = data["tradeoffs"]
    assert t and t[0]["kind"] == "warp_mesh" and t[0]["group"] == "reference"
    groups = {(x["group"], x["kind"]) for x in t}
    for kind in wa.kinds():
        d = wa.accel._REGISTRY[kind].defaults()
        if kind != "warp_mesh":
            assert ("triangle test", kind) in groups
        if "mailbox" in d:
            assert ("mailbox", kind) in groups
        if "expansion_passes" in d:
            assert [x["params"]["expansion_passes"] for x in t if x["group"] == "expansion passes"
                    and x["kind"] == kind] == report.EXPANSION_PASSES
        if "merge_alpha" in d:
            assert ("merge alpha", kind) in groups
    for x in t:
        _check(x, {"scene": str, "closed": bool, "group": str, "kind": str, "label": str, "params": dict}, "tradeoff")
        if "error_short" in x:
            continue
        _check(x, {"build_seconds": float, "memory_mib": float, "primary_mrays_1t": float,
                   "primary_ratio_1t": float, "diffuse_mrays_1t": float}, "tradeoff")
        assert x["closed"]  # the tiny preset's scene is the closed sphere
        _check(x, {"leak_rays": int, "inside_rays": int, "leak_rate": NUM}, "tradeoff")
        assert 0 <= x["leak_rays"] <= x["inside_rays"]
        assert math.isclose(x["leak_rate"], x["leak_rays"] / x["inside_rays"])


def test_sweeps(run):
    out, data, _ = run
    s = data["sweeps"]
    kinds = {p["kind"] for p in s}
    assert "warp_mesh" in kinds
    for kind, grid in report.SWEEPS["tiny"].items():
        if kind in wa.kinds() and all(p in wa.accel._REGISTRY[kind].defaults() for p in grid):
            assert kind in kinds
    for p in s:
        _check(p, {"scene": str, "kind": str, "label": str, "params": dict}, "sweep")
        if "error_short" not in p:
            _check(p, {"build_seconds": float, "memory_mib": float, "primary_mrays_1t": float}, "sweep")
    try:
        import matplotlib  # noqa: F401

        assert data["images"]["sweeps"]
    except ImportError:
        pass
    for png in data["images"].get("sweeps", []) + [data["images"]["heatmaps"]]:
        assert (out / png).exists()


def test_dynamic(run):
    _, data, _ = run
    assert len(data["dynamic"]) == 2
    for a in data["dynamic"]:
        _check(a, {"animation": str, "triangles": int, "frames": int, "timed_frames": int,
                   "rays_per_frame": int, "threads": int, "trace_repeats": int, "rows": list}, "dynamic")
        modes = {(r["kind"], r["mode"]) for r in a["rows"]}
        assert ("warp_mesh", "refit") in modes and ("warp_mesh", "rebuild") in modes
        assert {k for k, _ in modes} == set(wa.kinds())
        for r in a["rows"]:
            if "error" in r:
                continue
            _check(r, {"build_seconds": float, "trace_seconds": float, "build_ms": float, "trace_ms": float,
                       "fps": float, "ns_per_ray": float, "break_even": str, "ours_wrong": int,
                       "disagreements": int, "max_abs_dt": float}, "dynamic row")
            assert math.isclose(r["fps"], 1.0 / (r["build_seconds"] + r["trace_seconds"]))
            assert r["break_even"] in ("above", "below", "always", "never")
            assert (r["break_even_rays"] is None) == (r["break_even"] in ("always", "never"))


def test_break_even():
    # build 3 s slower, 1 s per ray faster than the reference: equal at 3 rays, pays above
    assert dynamic.break_even(4.0, 1.0, 1.0, 2.0) == (3.0, "above")
    assert dynamic.break_even(1.0, 2.0, 3.0, 1.0) == (2.0, "below")
    assert dynamic.break_even(1.0, 1.0, 2.0, 2.0) == (None, "always")
    assert dynamic.break_even(2.0, 2.0, 1.0, 1.0) == (None, "never")


def _leaves(x, nums, strs):
    if isinstance(x, dict):
        for k, v in x.items():
            strs.add(str(k))
            _leaves(v, nums, strs)
    elif isinstance(x, list):
        for v in x:
            _leaves(v, nums, strs)
    elif isinstance(x, bool) or x is None:
        pass
    elif isinstance(x, (int, float)):
        nums.add(x)
    elif isinstance(x, str):
        strs.add(x)


def test_markdown_only_from_json(run):
    _, data, md = run
    assert report.markdown_from_json(data) == md  # byte-equal: the file is a function of the JSON
    nums, strs = set(), set()
    _leaves(data, nums, strs)
    allowed = {report.fmt(v) for v in nums}
    # text that comes from JSON strings (names, labels, commit, date) is not a number of the summary
    text = md
    for s in sorted((s for s in strs if len(s) >= 4 or re.search(r"[A-Za-z]", s)), key=len, reverse=True):
        text = text.replace(s, " ")
    found = re.findall(r"(?<![\w.])\d+(?:\.\d+)?(?:e[+-]\d+)?", text)
    assert len(found) > 50  # the summary does have numbers
    stray = sorted({f for f in found if f not in allowed})
    assert not stray, f"numbers in the summary that no JSON value formats to: {stray[:20]}"
