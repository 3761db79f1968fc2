"""Benchmark the synthetic generator: seconds per 10-view scene, and how often each arrangement occurs.

    .venv/bin/python tools/bench_synth.py --timed 3 --scenes 100 --workers 2

The timing runs generate_sequence end to end (layout, settling, physics ground
truth, 10 rendered views, templates, files). The table counts the arrangements
placed on purpose (scene.json "arrangements") and the support cases that physics
found in the settled scenes, over ``--scenes`` layouts (no rendering).
"""

from __future__ import annotations

import argparse
import collections
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import networkx as nx

from supportmap.datasets.synthetic import generate_sequence, scene_seed
from supportmap.datasets.synthetic.writer import build_scene


def _depth(support: list, props: set[int]) -> int:
    g = nx.DiGraph([(r.supported, r.supporter) for r in support if r.supported in props and r.supporter in props])
    return (nx.dag_longest_path_length(g) + 1) if g.number_of_edges() else 1


def scene_stats(seed: int) -> dict:
    """Arrangements and physics support cases of one layout."""
    scene = build_scene(seed)
    props = {b.id for b in scene.layout.props}
    sup = scene.truth.support
    prop_sup = [r for r in sup if r.supported in props]
    by_obj = collections.defaultdict(set)
    for r in prop_sup:
        by_obj[r.supported].add(r.supporter)
    g = nx.DiGraph([(r.supported, r.supporter) for r in prop_sup if r.supporter in props])
    g.add_nodes_from(props)
    level = {}
    for p in reversed(list(nx.topological_sort(g))):  # supporters first
        level[p] = 1 + max((level[s] for s in g.successors(p)), default=0)
    two_level = any(len({level[s] for s in sups if s in props}) > 1 for sups in by_obj.values())
    return {
        "arrangements": list(scene.layout.arrangements),
        "n_props": len(props),
        "attempts": scene.attempts,
        "cases": {
            "side support (physics)": any(int(r.type) == 2 for r in prop_sup),
            "containment (physics)": any(int(r.type) == 3 for r in prop_sup),
            "two or more supporters (physics)": any(len(s) > 1 for s in by_obj.values()),
            "supporters at two levels (physics)": two_level,
            "hierarchy >= 3 high (physics)": _depth(sup, props) >= 3,
            "on a different plane than the table (physics)": any(r.supporter not in props and r.supporter != 4
                                                                 for r in prop_sup),
        },
    }


def main() -> None:
    """Run the benchmark and print a plain-text report."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timed", type=int, default=3, help="10-view scenes to time end to end")
    ap.add_argument("--scenes", type=int, default=100, help="layouts for the arrangement table")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        times, cpu = [], []
        for i in range(args.timed):
            t, c = time.perf_counter(), time.process_time()
            generate_sequence(Path(tmp) / f"s{i}", seed=scene_seed(args.seed, i), n_views=10)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
    if times:
        print(f"10-view scene, end to end: wall mean {sum(times) / len(times):.2f} s (min {min(times):.2f}, "
              f"max {max(times):.2f}), CPU mean {sum(cpu) / len(cpu):.2f} s, over {len(times)} scenes")

    seeds = [scene_seed(args.seed + 1, i) for i in range(args.scenes)]
    t = time.perf_counter()
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        stats = list(pool.map(scene_stats, seeds))
    print(f"{args.scenes} layouts settled + ground-truthed in {time.perf_counter() - t:.1f} s "
          f"with {args.workers} workers")
    arr = collections.Counter()
    scenes_with = collections.Counter()
    for s in stats:
        arr.update(s["arrangements"])
        scenes_with.update(set(a.rstrip("0123456789") if a.startswith("stack") else a for a in s["arrangements"]))
    print(f"\n| arrangement (placed on purpose) | placements | scenes with it (of {len(stats)}) |")
    print("|---|---|---|")
    for name in sorted(arr):
        base = name.rstrip("0123456789") if name.startswith("stack") else name
        print(f"| {name} | {arr[name]} | {scenes_with[base] if base == name else ''} |")
    print(f"| stack (any height) | {sum(v for k, v in arr.items() if k.startswith('stack'))} | {scenes_with['stack']} |")
    print(f"\n| support case found by physics | scenes (of {len(stats)}) |")
    print("|---|---|")
    for case in stats[0]["cases"]:
        print(f"| {case} | {sum(s['cases'][case] for s in stats)} |")
    n = [s["n_props"] for s in stats]
    redraws = sum(s["attempts"] - 1 for s in stats)
    print(f"\nprops per scene: mean {sum(n) / len(n):.1f}, min {min(n)}, max {max(n)}; "
          f"layouts redrawn as unstable: {redraws}")


if __name__ == "__main__":
    main()
