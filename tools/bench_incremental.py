"""Incremental runs measured: one view added to a 12-view result against a from-scratch 13-view run.

For each generated scene (13 views, circular; ``--domain``, seeds ``--seed`` on): run the first 12 views from
scratch with a cache, add the 13th view's files, run again in the same process (the incremental path: cached
poses kept, the new view registered against its neighbours, old views' per-view outputs cache hits) and
time it; then run the 13 views from scratch without a cache. The two results are compared after a relabelling
of global ids: each global region is named by the ground-truth object it covers most (labels/ of the views),
and the global relations (support.json "global": supported, supporter, type) and the orders (order.json:
target and order) must be equal. Prints per scene and in all: the fraction equal and the add's time
(median, max), with its registration and region-table parts.

    .venv/bin/python tools/bench_incremental.py --scenes 6 --seed 6000 --domain base
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _objects(res, seq) -> dict[int, int]:
    """Global id -> the ground-truth object id its pixels cover most, over the result's views."""
    votes: dict[int, dict[int, int]] = {}
    for img, i in zip(res.regions, res.view_ids):
        truth = seq.views[i].labels
        for g in np.unique(img):
            if g == 0:
                continue
            ids, counts = np.unique(truth[img == g], return_counts=True)
            for o, c in zip(ids.tolist(), counts.tolist()):
                votes.setdefault(int(g), {})[o] = votes.get(int(g), {}).get(o, 0) + c
    return {g: max(v, key=v.get) for g, v in votes.items()}


def _answer(res, seq) -> tuple[set, dict]:
    """The result's global relations and orders in ground-truth object ids (what must not depend on history)."""
    name = _objects(res, seq)
    rel = {(name.get(int(r["supported"])), name.get(int(r["supporter"])), r["type"]) for r in res.support["global"]}
    orders = {name.get(int(o["target"])): [name.get(int(x)) for x in o["order"]] for o in res.orders}
    return rel, orders


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--seed", type=int, default=6000)
    ap.add_argument("--domain", default="base")
    ap.add_argument("--views", type=int, default=13)
    ap.add_argument("--regions", default="labels", choices=("labels", "segment"))
    ap.add_argument("--outputs", action="store_true", help="also build the map, overlays and report (off: the "
                    "result's data only)")
    ap.add_argument("--in-process", action="store_true", help="keep what the process holds in memory between "
                    "the two runs (prepared views, T_R's memo, decoded images), as `supportmap watch` does (off: "
                    "as a new `run --resume` process, from the run's cache only)")
    ap.add_argument("--no-read-memo", action="store_true", help="decode every view's images on each read "
                    "(read_sequence's in-process memo off), to compare")
    ap.add_argument("--keep", type=Path, default=None, help="folder for the scenes (default: a temporary one)")
    args = ap.parse_args()

    from supportmap import incremental
    from supportmap.config import load_config
    from supportmap.datasets import native
    from supportmap.datasets.native import read_sequence
    from supportmap.datasets.synthetic import generate_sequence
    from supportmap.multiview.region_table import MEMO
    from supportmap.pipeline import run_pipeline

    out_cfg = {} if args.outputs else {"output": {"report": False, "overlays": False, "map": False}}
    cfg = load_config(segmentation={"regions": args.regions}, **out_cfg)
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_incremental_"))
    n = args.views
    if args.no_read_memo:
        native.READ_MEMO = 0
    adds, regs, maps, reads, equal = [], [], [], [], []
    for s in range(args.scenes):
        seed = args.seed + s
        full = root / f"scene_{seed}"
        if not (full / "camera.json").is_file():
            generate_sequence(full, seed=seed, n_views=n, templates=0,
                              domain=None if args.domain == "base" else args.domain)
        grow, cache = root / f"grow_{seed}", root / f".cache_{seed}"
        shutil.rmtree(grow, ignore_errors=True)
        shutil.rmtree(cache, ignore_errors=True)
        grow.mkdir()
        for name in ("camera.json", "scene.json"):
            shutil.copy(full / name, grow / name)

        def add(k: int) -> None:
            for sub in ("color", "depth", "labels"):
                (grow / sub).mkdir(exist_ok=True)
                shutil.copy(full / sub / f"{k:06d}.png", grow / sub / f"{k:06d}.png")

        for k in range(n - 1):
            add(k)
        run_pipeline(read_sequence(grow), cfg, cache_dir=cache)
        add(n - 1)
        if not args.in_process:   # as a new `run --resume` process: nothing prepared or memoised in memory
            incremental._PREPARED.clear()
            MEMO.clear()
            native._READ.clear()
        t = time.perf_counter()
        grown = read_sequence(grow)
        reads.append(time.perf_counter() - t)
        res = run_pipeline(grown, cfg, cache_dir=cache)
        adds.append(time.perf_counter() - t)
        regs.append(res.timings.get("registration", 0.0))
        maps.append(res.timings.get("mapping", 0.0))
        scratch = run_pipeline(read_sequence(grow), cfg)
        seq = read_sequence(full)
        a, b = _answer(res, seq), _answer(scratch, seq)
        same = a == b
        equal.append(same)
        print(f"seed {seed}: add {adds[-1]:.2f} s (reading {reads[-1]:.2f} s, registration {regs[-1]:.2f} s, "
              f"region table {maps[-1]:.2f} s, "
              f"per view {res.timings.get('per_view', 0.0):.2f} s), views {len(res.view_ids)}/{n} "
              f"(from scratch {len(scratch.view_ids)}), relations {'equal' if a[0] == b[0] else 'differ'}, "
              f"orders {'equal' if a[1] == b[1] else 'differ'}", flush=True)
    print(f"{sum(equal)}/{len(equal)} scenes equal to a from-scratch run ({sum(equal) / len(equal):.0%}); "
          f"add: median {statistics.median(adds):.2f} s, max {max(adds):.2f} s; reading median "
          f"{statistics.median(reads):.2f} s; registration median "
          f"{statistics.median(regs):.2f} s; region table median {statistics.median(maps):.2f} s")


if __name__ == "__main__":
    main()
