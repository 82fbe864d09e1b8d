"""Declarative build parameters: each kind lists its parameters once (type, range, default, doc);
validation is the same for every kind (a wrong type is a TypeError, a value out of range a
ValueError, both naming the kind and the parameter), and the README's parameter table is generated
from the same declarations (``python -m warp_accel params``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

KINDS = ("int", "number", "str", "bool", "bytes")


class BudgetError(ValueError, MemoryError):
    """A build that would exceed its memory budget (or a size limit of its layout), raised before
    allocating; its message names the parameter to change. Both a ValueError (a parameter problem)
    and a MemoryError, so callers of any kind catch it either way."""


def check_budget(kind: str, need_bytes: int, budget, what: str, lower: str = ""):
    """Raises BudgetError when ``need_bytes`` (an exact int, never wrapped) exceeds ``budget``."""
    need_bytes = int(need_bytes)
    if need_bytes > budget:
        hint = f"; lower {lower} or raise max_memory_bytes" if lower else "; raise max_memory_bytes"
        raise BudgetError(f"{kind}: {what} needs {need_bytes} bytes ({need_bytes / 2**20:.1f} MiB) > "
                          f"max_memory_bytes={budget}{hint}")


def _is_int(x):
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _is_number(x):
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


@dataclass(frozen=True)
class Param:
    """One build parameter. ``type``: "int", "number" (int or float, finite), "bytes" (a positive
    number of bytes, int or float), "str" (one of ``choices``), "bool". ``lo``/``hi``: inclusive
    bounds unless ``lo_open``/``hi_open``. ``none``: None is allowed (its meaning in ``doc``)."""

    default: object
    doc: str
    type: str = "number"
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple = field(default_factory=tuple)
    none: bool = False

    def __post_init__(self):
        if self.type not in KINDS:
            raise ValueError(f"Param type must be one of {KINDS}, got {self.type!r}")

    def check(self, kind: str, name: str, v):
        if v is None:
            if self.none:
                return
            raise TypeError(f"{kind}: {name} must not be None")
        where = f"{kind}: {name}"
        if self.type == "bool":
            if not isinstance(v, (bool, np.bool_)):
                raise TypeError(f"{where} must be True or False, got {v!r}")
            return
        if self.type == "str":
            if not isinstance(v, str):
                raise TypeError(f"{where} must be a string, got {type(v).__name__}")
            if self.choices and v not in self.choices:
                raise ValueError(f"{where} must be one of {list(self.choices)}, got {v!r}")
            return
        if self.type == "int" and not _is_int(v):
            raise TypeError(f"{where} must be an int, got {type(v).__name__} {v!r}")
        if self.type in ("number", "bytes") and not _is_number(v):
            raise TypeError(f"{where} must be a number, got {type(v).__name__} {v!r}")
        if not math.isfinite(float(v)):
            raise ValueError(f"{where} must be finite, got {v!r}")
        lo = 0.0 if self.type == "bytes" and self.lo is None else self.lo
        lo_open = True if self.type == "bytes" and self.lo is None else self.lo_open
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise ValueError(f"{where} must be {self.range_text()}, got {v!r}")
        if self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi):
            raise ValueError(f"{where} must be {self.range_text()}, got {v!r}")

    def range_text(self) -> str:
        if self.type == "bool":
            return "True / False"
        if self.type == "str":
            return " / ".join(repr(c) for c in self.choices) if self.choices else "a string"
        if self.type == "bytes" and self.lo is None:
            return "> 0 bytes"
        lo, hi = self.lo, self.hi
        what = "an int" if self.type == "int" else "a number"
        if lo is not None and hi is not None:
            return f"{what} in {'(' if self.lo_open else '['}{_num(lo)}, {_num(hi)}{')' if self.hi_open else ']'}"
        if lo is not None:
            return f"{what} {'>' if self.lo_open else '>='} {_num(lo)}"
        if hi is not None:
            return f"{what} {'<' if self.hi_open else '<='} {_num(hi)}"
        return what


def _num(x):
    if isinstance(x, float) and x.is_integer() and abs(x) < 1e6:
        return str(int(x))
    return repr(x) if not isinstance(x, float) else f"{x:g}"


def _default_text(p: Param) -> str:
    v = p.default
    if p.type == "bytes" and _is_number(v) and v >= 2**20:
        return f"{v / 2**30:g} GiB" if v >= 2**30 else f"{v / 2**20:g} MiB"
    return repr(v)


def markdown_table(registry) -> str:
    """The parameter table of every registered kind (the README's, generated)."""
    lines = ["| kind | parameter | default | allowed | meaning |", "|---|---|---|---|---|"]
    for kind, cls in registry.items():
        schema = cls.schema()
        if not schema:
            legacy = cls.defaults()
            if not legacy:
                lines.append(f"| `{kind}` | – | | | no parameters |")
            for i, (name, v) in enumerate(legacy.items()):
                lines.append(f"| {f'`{kind}`' if i == 0 else ''} | `{name}` | `{v!r}` | (not declared) | see "
                             f"`help(wa.accel._REGISTRY['{kind}'])` |")
            continue
        first = True
        for name, p in schema.items():
            allowed = p.range_text() + (" or None" if p.none else "")
            doc = " ".join(p.doc.split()).replace("|", "/")
            lines.append(f"| {f'`{kind}`' if first else ''} | `{name}` | `{_default_text(p)}` | {allowed} | {doc} |")
            first = False
    lines.append("")
    lines.append("Every kind also takes `triangle_test`: 'watertight' (default; shared edges never leak) or "
                 "'fast' (Möller–Trumbore on precomputed edges; may leak at shared edges).")
    return "\n".join(lines) + "\n"
