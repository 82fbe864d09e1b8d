"""Which structure to pick, from the benchmark's own numbers: per scene class, every kind's geometric
mean (over the class's scenes) of its one-thread speed ratios to wp.Mesh on primary, shadow and
diffuse rays, its memory per triangle and its build time against wp.Mesh's; and one plot per class of
speed against memory ("classic vs modern": every kind, the peers included).

    python bench/pick.py                                  # docs/benchmark-results.json -> stdout
    python bench/pick.py --plots docs/pick                # and one PNG per class (needs matplotlib)

The README's "Which to pick" block is this script's markdown (bench/readme_tables.py regenerates it).
Scene classes: the benchmark's own (interior: viewed from inside, object: from outside), except the
vegetation mesh (foliage), the procedural teapot-in-a-stadium (sparse) and scenes under 10K triangles
(small: too few triangles for a structure to matter)."""

import argparse
import json
import math
import os

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RAYS = ("primary", "shadow", "diffuse")
CLASSES = ("interior", "object", "foliage", "sparse", "small")
# classes the benchmark's view rule cannot tell (it knows inside vs outside only)
NAMED_CLASS = {"white_birch.ply": "foliage", "stadium": "sparse"}
SMALL = 10_000


def scene_class(s) -> str:
    if s["scene"] in NAMED_CLASS:
        return NAMED_CLASS[s["scene"]]
    if s["triangles"] < SMALL:
        return "small"
    return s["class"]


def _geomean(xs):
    xs = [x for x in xs if x is not None and x > 0 and math.isfinite(x)]
    return math.exp(sum(math.log(x) for x in xs) / len(xs)) if xs else None


def _reference_row(s):
    for r in s["rows"]:
        if r["role"] == "speed reference":
            return r
    return next((r for r in s["rows"] if r["kind"] == "warp_mesh"), None)


def table(data) -> dict:
    """class -> kind -> {"scenes", "primary"/"shadow"/"diffuse" (geomean ratio), "bytes_per_tri"
    (geomean), "build_ratio" (geomean)}; default variants and peers only."""
    out = {}
    for s in data["scenes"]:
        cls = scene_class(s)
        ref = _reference_row(s)
        summary = {r["kind"]: r for r in s["summary"]["rows"]}
        per = out.setdefault(cls, {})
        for r in s["rows"]:
            if r.get("variant") not in ("default", None) and r["role"] != "peer":
                continue
            if r["role"] == "speed reference" or r["kind"] not in summary:
                continue
            k = r["kind"]
            e = per.setdefault(k, {"scenes": 0, **{ray: [] for ray in RAYS}, "bytes_per_tri": [], "build_ratio": []})
            e["scenes"] += 1
            for ray in RAYS:
                e[ray].append(summary[k][ray]["ratio"])
            if r["role"] != "peer":  # a peer's memory is not exposed
                e["bytes_per_tri"].append(r["memory_bytes"] / max(1, s["triangles"]))
            if ref is not None and ref["build_seconds"] > 0:
                e["build_ratio"].append(r["build_seconds"] / ref["build_seconds"])
    for per in out.values():
        for e in per.values():
            for key in RAYS + ("bytes_per_tri", "build_ratio"):
                e[key] = _geomean(e[key])
    return out


def _fmt(x, unit="x"):
    if x is None:
        return "-"
    return f"{x:.3g}{unit}"


def markdown(data) -> str:
    t = table(data)
    meta = data["meta"]
    lines = [f"From `docs/benchmark-results.json` (commit {meta['commit']}, {meta['device']}, Warp {meta['warp']}, "
             f"one thread; `python bench/pick.py`). Each cell: the geometric mean over the class's scenes of the "
             f"kind's speed ×wp.Mesh (primary / shadow / diffuse), then memory in bytes per triangle and build "
             f"time ×wp.Mesh. **Bold**: the fastest of our kinds for that ray type in that class.", ""]
    classes = [c for c in CLASSES if c in t]
    scenes = {c: sorted(s["scene"] for s in data["scenes"] if scene_class(s) == c) for c in classes}
    lines.append("| kind | " + " | ".join(f"{c} ({len(scenes[c])})" for c in classes) + " |")
    lines.append("|---|" + "---|" * len(classes))
    kinds = []
    for c in classes:
        kinds += [k for k in t[c] if k not in kinds]
    best = {}
    for c in classes:
        for ray in RAYS:
            ours = [(e[ray], k) for k, e in t[c].items() if e[ray] is not None and k != "embree"]
            best[c, ray] = max(ours)[1] if ours else None
    for k in kinds:
        cells = []
        for c in classes:
            e = t[c].get(k)
            if e is None:
                cells.append("-")
                continue
            sp = "/".join(f"**{_fmt(e[ray])}**" if best[c, ray] == k else _fmt(e[ray]) for ray in RAYS)
            cells.append(f"{sp}; {_fmt(e['bytes_per_tri'], ' B')}; build {_fmt(e['build_ratio'])}")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    lines += ["", "Scenes per class: " + "; ".join(f"{c}: {', '.join(scenes[c])}" for c in classes) + "."]
    return "\n".join(lines) + "\n"


def plots(data, outdir) -> list:
    """One PNG per class: speed ×wp.Mesh (primary, geomean) against bytes per triangle, every kind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = table(data)
    os.makedirs(outdir, exist_ok=True)
    written = []
    for c in (c for c in CLASSES if c in t):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for k, e in sorted(t[c].items()):
            if e["primary"] is None:
                continue
            x = e["bytes_per_tri"]
            if x is None:  # a peer: memory unknown, drawn at the left edge
                ax.axhline(e["primary"], ls=":", color="gray")
                ax.annotate(k, (0.01, e["primary"]), xycoords=("axes fraction", "data"), fontsize=8, color="gray")
                continue
            ax.scatter([x], [e["primary"]], s=24)
            ax.annotate(k, (x, e["primary"]), fontsize=8, xytext=(3, 3), textcoords="offset points")
        ax.axhline(1.0, color="black", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("memory, bytes per triangle")
        ax.set_ylabel("primary rays, speed x wp.Mesh (geomean)")
        ax.set_title(f"{c}: speed vs memory ({data['meta']['device']}, one thread)")
        fig.tight_layout()
        path = os.path.join(outdir, f"{c}.png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", default=os.path.join(ROOT, "docs", "benchmark-results.json"))
    ap.add_argument("--plots", help="folder for one PNG per scene class")
    a = ap.parse_args(argv)
    with open(a.json) as f:
        data = json.load(f)
    print(markdown(data), end="")
    if a.plots:
        for p in plots(data, a.plots):
            print(f"wrote {p}")


if __name__ == "__main__":
    main()
