"""End-to-end speed of `supportmap run`: a 12-view 640x480 circular scene, load + pipeline + writing results.

    .venv/bin/python tools/bench_pipeline.py --root /tmp/bench_pipeline --repeat 3
    .venv/bin/python tools/bench_pipeline.py --root /tmp/bench_pipeline --per-view serial   # compare modes

The scene is generated once and cached under --root. Each repetition loads the sequence, runs
``run_pipeline`` (with a fresh stage cache that is written but not read, as ``supportmap run`` does) and
writes the result folder. Printed: wall and CPU seconds per stage (CPU = the whole process, all threads,
while that stage ran: stages that overlap on background threads share it), the end-to-end total, the
running time of the main thread (the serial part: work on other threads or processes leaves it), the
CLI start-up cost (``python -X importtime -m supportmap.cli --help``) and one whole ``supportmap run``
in a subprocess (wall, and user + system CPU of the child).

On a shared machine wall seconds say little: the kernel shares the cores between sessions (autogroup
scheduling), so extra threads do not shorten a loaded run. CPU seconds and the main thread's running
time are the steadier numbers; on an idle 2-core machine the wall time is at least
max(main thread, CPU / 2).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def scene(root: Path, n_views: int, seed: int) -> Path:
    """The benchmark scene (generated once, cached under ``root``)."""
    from supportmap.datasets.synthetic import generate_sequence

    out = root / f"scene_v{n_views:02d}_s{seed}"
    if not (out / "scene.json").is_file():
        generate_sequence(out, seed=seed, n_views=n_views)
    return out


def main_thread_running() -> float:
    """Seconds the calling thread has run on a core (/proc schedstat): a lower bound of the idle-machine wall time.

    Work moved to other threads or processes leaves this number; waiting for a core (other users' load)
    does not enter it.
    """
    try:
        return int(Path("/proc/thread-self/schedstat").read_text().split()[0]) / 1e9
    except (OSError, ValueError):
        return float("nan")


def children_cpu() -> float:
    """CPU seconds of finished child processes (the per-view stage's worker processes, when used)."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _cpu_timer(pipeline) -> None:
    """Give an older pipeline's stage timer CPU seconds too (to measure a checkout from before they existed)."""
    from contextlib import contextmanager

    old = pipeline._Timer

    class Timer(old):
        @contextmanager
        def __call__(self, stage: str):
            c = time.process_time()
            with old.__call__(self, stage):
                yield
            pipeline.LAST_CPU[stage] = pipeline.LAST_CPU.get(stage, 0.0) + time.process_time() - c

    pipeline._Timer = Timer
    pipeline.LAST_CPU = {}


def run_once(path: Path, regions: str, per_view: str | None, method: str | None = None) -> dict:
    """Load, run and write once; wall and CPU seconds per stage."""
    from supportmap import pipeline
    from supportmap.config import load_config
    from supportmap.datasets.native import read_sequence
    from supportmap.pipeline import run_pipeline
    from supportmap.results import write_results

    try:
        from supportmap.startup import prewarm
    except ImportError:  # a checkout from before it
        prewarm = None
    old_timer = getattr(pipeline, "_Timer", None)   # a checkout from before supportmap/stages.py
    if old_timer is not None and not hasattr(old_timer, "add"):
        if not hasattr(pipeline, "LAST_CPU"):
            _cpu_timer(pipeline)
        pipeline.LAST_CPU.clear()

    overrides: dict = {"segmentation": {"regions": regions}}
    if per_view is not None:
        overrides["pipeline"] = {"per_view_workers": per_view}
    if method is not None:
        overrides["inference"] = {"method": method}
    config = load_config(**overrides)
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
        t0, c0, k0, m0 = time.perf_counter(), time.process_time(), children_cpu(), main_thread_running()
        if prewarm is not None:
            prewarm(config)    # as `supportmap run` does, before loading
        seq = read_sequence(path)
        t1, c1 = time.perf_counter(), time.process_time()
        res = run_pipeline(seq, config, cache_dir=Path(tmp) / "cache", resume=False)
        t2, c2 = time.perf_counter(), time.process_time()
        write_results(Path(tmp) / "out", res)
        t3, c3, m3 = time.perf_counter(), time.process_time(), main_thread_running()
    wall = {"load": t1 - t0, **{k: v for k, v in res.timings.items() if k != "total"},
            "pipeline": t2 - t1, "writing": t3 - t2, "end_to_end": t3 - t0}
    cpu = {"load": c1 - c0, **getattr(res, "cpu_timings", getattr(pipeline, "LAST_CPU", {})), "pipeline": c2 - c1, "writing": c3 - c2,
           "end_to_end": c3 - c0, "worker_processes": children_cpu() - k0}
    return {"wall": wall, "cpu": cpu, "main_thread": m3 - m0,
            "n_views": len(res.view_ids), "n_regions": len(res.region_ids),
            "load_average": os.getloadavg()[0]}


def cli_startup() -> dict:
    """Seconds to start the CLI (``--help``) and the slowest imports (``-X importtime``, cumulative)."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    t = time.perf_counter()
    subprocess.run([PY, "-m", "supportmap.cli", "--help"], capture_output=True, env=env, check=True, cwd=ROOT)
    wall = time.perf_counter() - t
    r = subprocess.run([PY, "-X", "importtime", "-m", "supportmap.cli", "--help"], capture_output=True, text=True,
                       env=env, cwd=ROOT)
    rows = []
    for line in r.stderr.splitlines():
        m = re.match(r"import time:\s+(\d+) \|\s+(\d+) \|(\s*)(\S+)", line)
        if m:
            rows.append((int(m.group(2)) / 1e6, len(m.group(3)), m.group(4)))
    top = sorted((x for x in rows if x[1] <= 3), reverse=True)[:8]   # top-level and one level down
    heavy = {name: round(s, 3) for s, _, name in rows if name in ("open3d", "mujoco", "sklearn", "pydantic",
                                                                  "scipy", "networkx", "cv2", "yaml")}
    return {"help_wall": wall, "top": [(name, round(s, 3)) for s, _, name in top], "heavy_imported": heavy}


def cli_run(path: Path, method: str | None = None) -> dict:
    """One ``supportmap -q run`` of the scene in a subprocess: wall seconds and the child's CPU seconds."""
    extra = [] if method is None else ["--method", method]
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_cli_") as tmp:
        k, t = children_cpu(), time.perf_counter()
        r = subprocess.run([PY, "-m", "supportmap.cli", "-q", "run", str(path), "--out", str(Path(tmp) / "out"), *extra],
                           capture_output=True, text=True, cwd=tmp)
        wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"supportmap run failed: {r.stderr[-2000:]}")
    return {"wall": wall, "cpu": children_cpu() - k}


def table(runs: list[dict]) -> str:
    """Markdown table: stage, wall and CPU seconds (median over the runs)."""
    stages = list(dict.fromkeys(k for r in runs for k in r["wall"]))
    lines = ["| stage | wall s | CPU s |", "|---|---:|---:|"]
    for s in stages:
        w = sorted(r["wall"].get(s, 0.0) for r in runs)[len(runs) // 2]
        c = sorted(r["cpu"].get(s, 0.0) for r in runs)[len(runs) // 2]
        lines.append(f"| {s} | {w:.2f} | {c:.2f} |")
    return "\n".join(lines)


def main() -> None:
    """Command line: see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=Path("/tmp/bench_pipeline"), help="scene cache folder")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--regions", default="segment", choices=["segment", "labels"])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--method", default=None, choices=["rules", "hierarchical", "map"],
                    help="inference.method (default: the config's)")
    ap.add_argument("--per-view", default=None, help="pipeline.per_view_workers (serial | threads | processes)")
    ap.add_argument("--no-startup", action="store_true", help="skip the CLI start-up measurement")
    ap.add_argument("--no-cli", action="store_true", help="skip the `supportmap run` subprocess")
    ap.add_argument("--json", type=Path, default=None, help="also write all numbers here")
    args = ap.parse_args()

    path = scene(args.root, args.views, args.seed)
    runs = [run_once(path, args.regions, args.per_view, args.method) for _ in range(args.repeat)]
    out: dict = {"scene": str(path), "regions": args.regions, "per_view": args.per_view, "runs": runs}
    print(f"scene {path} ({runs[0]['n_views']} views, {runs[0]['n_regions']} global regions), "
          f"regions={args.regions}, method={args.method or 'default'}, per-view={args.per_view or 'default'}, median of {len(runs)}; "
          f"load average {runs[-1]['load_average']:.1f}")
    print(table(runs))
    print("end to end per run, wall / CPU (all threads and worker processes) / main thread running (s): "
          + ", ".join(f"{r['wall']['end_to_end']:.2f}/{r['cpu']['end_to_end'] + r['cpu']['worker_processes']:.2f}"
                      f"/{r['main_thread']:.2f}" for r in runs))
    if not args.no_startup:
        out["startup"] = cli_startup()
        st = out["startup"]
        print(f"CLI start-up (--help): {st['help_wall']:.2f} s wall; slowest imports (cumulative s): {st['top']}")
        print(f"heavy modules imported by --help: {st['heavy_imported'] or 'none'}")
    if not args.no_cli:
        out["cli_run"] = cli_run(path, args.method)
        print(f"supportmap -q run (subprocess): {out['cli_run']['wall']:.2f} s wall, "
              f"{out['cli_run']['cpu']:.2f} s CPU")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
