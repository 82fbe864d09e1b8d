"""Collisions of the hashed grid's two hash functions: per scene, the default build with hash='fnv1' and
hash='multiplicative' (same cells, same table size), then HashedGridAccel.probe_stats(): keys compared
per lookup of a stored cell and of an empty one (mean, max) over every cell of the grid.

    python bench/hash_probes.py --out docs/hash-probes.md                  # the shared scenes + stadium
    python bench/hash_probes.py --scenes stadium stanford_bunny

MRay/s of the two hashes: bench/benchmark.py --kinds hashed_grid --variants --only hash=fnv1 (the default is multiplicative)."""

import argparse
import os
import sys

import warp as wp

wp.config.log_level = wp.LOG_WARNING

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import benchmark as B  # noqa: E402  (scene names resolved as the main benchmark does)
import warp_accel as wa  # noqa: E402

HASHES = ("fnv1", "multiplicative")


def probe_rows(scene):
    rows = []
    for h in HASHES:
        g = wa.build(scene, "hashed_grid", hash=h)
        rows.append(dict(hash=h, cells=int(g.stats["cells"]), memory_bytes=g.memory_bytes(), **g.probe_stats()))
    return rows


def markdown(command, results):
    lines = ["```", command, "```", "",
             f"Warp {wp.config.version}, commit {B.git_commit()}. Keys compared per lookup (mean / max) over every "
             "cell of the grid: stored cells (found) and empty ones (missed); capped: lookups past max_probe.", "",
             "| scene | triangles | hash | grid cells | found mean / max | missed mean / max | capped | MiB |",
             "|---|---:|---|---:|---:|---:|---:|---:|"]
    for name, n, rows in results:
        for r in rows:
            lines.append(f"| {name} | {n:,} | {r['hash']} | {r['cells']:,} | {r['found_mean']:.2f} / {r['found_max']} | "
                         f"{r['empty_mean']:.2f} / {r['empty_max']} | {r['capped']} | {r['memory_bytes'] / 2**20:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=None, help="default: every shared scene and the stadium")
    ap.add_argument("--out", default=None, help="markdown file")
    args = ap.parse_args(argv)
    specs = args.scenes or sorted(f for f in os.listdir(wa.scene.scenes_dir()) if f.endswith(".ply")) + ["stadium"]
    results = []
    for spec in specs:
        scene = B.resolve_scene(spec)
        results.append((spec, scene.num_triangles, probe_rows(scene)))
    md = markdown("python bench/hash_probes.py " + " ".join(argv if argv is not None else sys.argv[1:]), results)
    print(md)
    if args.out:
        with open(args.out, "w") as f:
            f.write(md)


if __name__ == "__main__":
    main()
