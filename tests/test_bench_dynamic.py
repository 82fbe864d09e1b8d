"""bench/dynamic.py on a tiny animation: every kind rebuilt, wp.Mesh refit, our refit/auto rows; exact
against the rebuilt wp.Mesh (oracle-adjudicated); the break-even arithmetic."""

import math
import os
import sys

import warp_accel as wa

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench"))

import dynamic  # noqa: E402


def test_dynamic_rows():
    res = dynamic.run_dynamic(kinds=["bvh", "uniform_grid"], frames=3, sheet_res=12, copies=2, width=16, height=12,
                              repeats=1)
    assert len(res) == 2
    for a in res:
        assert a["timed_frames"] == 2 and a["rays_per_frame"] == 16 * 12
        modes = {(r["kind"], r["mode"]) for r in a["rows"]}
        assert modes == {("warp_mesh", "rebuild"), ("warp_mesh", "refit"), ("bvh", "rebuild"), ("bvh", "refit"),
                         ("bvh", "auto"), ("uniform_grid", "rebuild")}
        for r in a["rows"]:
            assert "error" not in r, r
            assert r["ours_wrong"] == 0, r
            assert math.isclose(r["fps"], 1.0 / (r["build_seconds"] + r["trace_seconds"]))
            assert r["break_even"] in ("above", "below", "always", "never")
            assert (r["break_even_rays"] is None) == (r["break_even"] in ("always", "never"))
            if r["mode"] in ("refit", "auto") and r["kind"] == "bvh":
                assert len(r["updates"]) == 2 and r["sah_growth_last"] > 0.0
                assert set(r["updates"]) <= ({"refit"} if r["mode"] == "refit" else {"refit", "refit+rebuild"})


def test_break_even():
    # build 3 s slower, 1 s per ray faster than the reference: equal at 3 rays, pays above
    assert dynamic.break_even(4.0, 1.0, 1.0, 2.0) == (3.0, "above")
    assert dynamic.break_even(1.0, 2.0, 3.0, 1.0) == (2.0, "below")
    assert dynamic.break_even(1.0, 1.0, 2.0, 2.0) == (None, "always")
    assert dynamic.break_even(2.0, 2.0, 1.0, 1.0) == (None, "never")
