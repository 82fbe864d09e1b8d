"""Build parameters: every kind declares them once (warp_accel.params.Param); a wrong type is a TypeError
and a value out of range a ValueError for every kind alike, before anything is built; budgets raise
BudgetError (a ValueError and a MemoryError); the README's table is generated from the declarations."""

import math
import os

import numpy as np
import pytest

import warp_accel as wa
from warp_accel.params import BudgetError, markdown_table

TRI_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
TRI_F = np.array([[0, 1, 2]], np.int32)
README = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md")


def declared():
    for kind in wa.kinds():
        for name, p in wa.accel._REGISTRY[kind].schema().items():
            yield pytest.param(kind, name, p, id=f"{kind}.{name}")


def bad_values(p):
    """(value, exception) pairs the declaration must refuse."""
    out = [(object(), TypeError)]
    if not p.none:
        out.append((None, TypeError))
    if p.type == "bool":
        out.append((1, TypeError))
    elif p.type == "str":
        out.append((3, TypeError))
        if p.choices:
            out.append(("no-such-choice", ValueError))
    else:
        out += [("1", TypeError), (True, TypeError), (math.nan, ValueError if p.type != "int" else TypeError),
                (math.inf, ValueError if p.type != "int" else TypeError)]
        if p.type == "int":
            out.append((1.5, TypeError))
        lo = 0.0 if p.type == "bytes" and p.lo is None else p.lo
        if lo is not None:
            out.append((lo if (p.lo_open or p.type == "bytes" and p.lo is None) else lo - 1, ValueError))
        if p.hi is not None:
            out.append((p.hi if p.hi_open else p.hi + 1, ValueError))
    return out


@pytest.mark.parametrize("kind,name,p", list(declared()))
def test_declared_parameter_is_validated(kind, name, p):
    scene = wa.Scene(TRI_V, TRI_F)
    p.check(kind, name, p.default)  # the default is allowed
    for value, exc in bad_values(p):
        with pytest.raises(exc, match=f"{kind}: {name}"):
            wa.build(scene, kind, **{name: value})


@pytest.mark.parametrize("kind", wa.kinds())
def test_unknown_parameter_is_a_type_error(kind):
    with pytest.raises(TypeError, match="unknown parameters"):
        wa.build(wa.Scene(TRI_V, TRI_F), kind, no_such_parameter=1)


@pytest.mark.parametrize("kind", [k for k in wa.kinds() if "max_memory_bytes" in wa.accel._REGISTRY[k].schema()])
def test_budget_refusal_is_one_exception_for_every_kind(kind):
    from warp_accel.scenes.procedural import icosphere

    v, f = icosphere(3)
    with pytest.raises(BudgetError, match="max_memory_bytes") as e:
        wa.build(wa.Scene(v, f), kind, max_memory_bytes=1000)
    assert isinstance(e.value, ValueError) and isinstance(e.value, MemoryError)
    wa.build(wa.Scene(v, f), kind, max_memory_bytes=1e9)  # a float budget is a number of bytes too


# the kinds whose builds allocate through Accel.alloc, which counts every array until it is collected
PEAK_TRACKED = ["two_level_grid", "irregular_grid", "bvh"]  # the kd-tree makes leaves instead: test_kdtree


@pytest.mark.parametrize("kind", PEAK_TRACKED)
def test_budget_covers_the_tracked_peak(kind):
    """A budget of the build's tracked peak (or of its up-front estimate where that is larger) builds
    the same structure; one byte less refuses, up front or before the allocation that would pass it:
    every tracked array is checked, not only each pass's."""
    from warp_accel.scenes.procedural import icosphere

    v, f = icosphere(3)
    scene = wa.Scene(v, f)
    free = wa.build(scene, kind)
    peak = free.stats["peak_live_bytes"]
    assert peak >= free.memory_bytes() > 0
    need = max(peak, free.build_bytes_estimate() if hasattr(free, "build_bytes_estimate") else 0)
    fits = wa.build(scene, kind, max_memory_bytes=need)
    assert fits.stats["peak_live_bytes"] == peak and fits.memory_bytes() == free.memory_bytes()
    with pytest.raises(BudgetError, match="max_memory_bytes"):
        wa.build(scene, kind, max_memory_bytes=need - 1)


def test_readme_parameter_table_is_generated():
    text = open(README).read()
    begin, end = "<!-- params:begin -->\n", "<!-- params:end -->"
    assert begin in text and end in text, "README has no generated parameter table"
    table = text[text.index(begin) + len(begin):text.index(end)]
    want = markdown_table({k: wa.accel._REGISTRY[k] for k in wa.kinds()})
    assert table == want, "README parameter table is stale: regenerate with `python -m warp_accel params`"
