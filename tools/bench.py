"""Benchmarks: time and peak memory per stage on generated scenes, classifier calls, registration references.

    .venv/bin/python tools/bench.py --out results/bench            # the full set (long)
    .venv/bin/python tools/bench.py --out results/bench --quick    # a small subset

Every measured configuration runs in its own subprocess, so that ``ru_maxrss`` (peak
resident memory) belongs to that configuration alone; ``tracemalloc`` gives the peak of
Python/numpy allocations per stage (C++ allocations inside Open3D are not traced, maxrss
covers them). Times are measured with tracemalloc on. Output: bench.json and bench.md
under --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np

MiB = 1024.0 * 1024.0
FULL = {"views": [4, 8, 12, 18], "objects": [5, 10, 20, 40], "reg_views": [8, 12], "memory_views": [12, 50, 200],
        "memory_registered_views": [12]}
QUICK = {"views": [4, 8], "objects": [5, 10], "reg_views": [8], "memory_views": [12], "memory_registered_views": [12]}
OBJECT_VIEWS = 8  # views per scene in the objects sweep (4 views, 90 degrees apart, mostly fail to register)
VIEW_PROPS = 8  # props per scene in the views sweep


def maxrss_mib() -> float:
    """Peak resident memory of this process (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def hwm_mib() -> float:
    """Peak resident memory so far (VmHWM), to see which stage set the peak."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return maxrss_mib()


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and its finished children (all threads)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def scene(root: Path, n_views: int, n_props: int, seed: int) -> Path:
    """A generated scene (cached under ``root``)."""
    from supportmap.datasets.synthetic import generate_sequence

    out = root / f"v{n_views:03d}_p{n_props:02d}_s{seed}"
    if not (out / "scene.json").is_file():
        generate_sequence(out, seed=seed, n_views=n_views, n_props=n_props, templates=0)
    return out


# ---------------------------------------------------------------- one measured configuration (in a subprocess)

def time_view_substages() -> dict[str, dict[str, float]]:
    """Wrap the per-view stage's two steps (segment_view, infer_view_support) to add up their wall and thread-CPU s.

    The pipeline looks both up by name when it runs a view, so the wrappers see every call made in this
    process (the default threads mode); sums over views run on 2 threads can exceed the per_view wall time.
    """
    import functools
    import threading

    import supportmap.inference.segmentation as segmentation
    import supportmap.inference.support as support

    acc = {"segmentation": {"seconds": 0.0, "cpu": 0.0}, "inference": {"seconds": 0.0, "cpu": 0.0}}
    lock = threading.Lock()
    steps = ((segmentation, "segment_view", "segmentation"), (support, "infer_view_support", "inference"))
    for mod, name, key in steps:
        fn = getattr(mod, name)

        @functools.wraps(fn)  # keeps the signature, which the pipeline inspects for keyword arguments
        def timed(*args, _fn=fn, _key=key, **kwargs):
            t, c = time.perf_counter(), time.thread_time()
            try:
                return _fn(*args, **kwargs)
            finally:
                with lock:
                    acc[_key]["seconds"] += time.perf_counter() - t
                    acc[_key]["cpu"] += time.thread_time() - c

        setattr(mod, name, timed)
    return acc


def measure_pipeline(path: Path, regions: str, stage_memory: bool = True, given_poses: bool = False) -> dict:
    """Load, run and write one scene; wall and CPU seconds and peak traced memory per stage, maxrss overall."""
    import tempfile

    from supportmap.config import load_config
    from supportmap.datasets.native import read_sequence
    from supportmap.pipeline import run_pipeline
    from supportmap.results import write_results

    if stage_memory:
        tracemalloc.start()
    peaks: dict[str, float] = {}
    cpu: dict[str, float] = {}
    hwm: dict[str, float] = {}
    last = [cpu_seconds()]

    def mark(stage: str) -> None:
        # CPU between consecutive progress calls; "outputs" covers map + overlays + report
        now = cpu_seconds()
        cpu[stage] = cpu.get(stage, 0.0) + now - last[0]
        last[0] = now
        hwm[stage] = hwm_mib()
        if stage_memory:
            peaks[stage] = max(peaks.get(stage, 0.0), tracemalloc.get_traced_memory()[1] / MiB)
            tracemalloc.reset_peak()

    c0 = cpu_seconds()
    t_start = time.perf_counter()
    # the stage modules are imported up front (the pipeline would import them while registering): own entry
    sub = time_view_substages()
    t_imports = time.perf_counter() - t_start
    mark("imports")
    t0 = time.perf_counter()
    seq = read_sequence(path)
    t_load = time.perf_counter() - t0
    mark("load")
    config = load_config(segmentation={"regions": regions}, pipeline={"use_given_poses": given_poses},
                         output={"overlays": True, "report": True, "map": True})
    res = run_pipeline(seq, config, progress=lambda label: mark(_stage_of(label)))
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        write_results(Path(tmp) / "out", res)
    t_write = time.perf_counter() - t
    mark("writing")
    seconds = {"imports": t_imports, "load": t_load, **{k: float(v) for k, v in res.timings.items() if k != "total"}, "writing": t_write}
    seconds["end_to_end"] = time.perf_counter() - t_start
    cpu["end_to_end"] = cpu_seconds() - c0
    for key, v in sub.items():  # inside per_view: summed over the views
        seconds[key] = v["seconds"]
        cpu[f"{key} (in per_view)"] = v["cpu"]
    return {"scene": path.name, "n_views": len(seq), "n_objects": len(seq.annotations.objects),
            "n_props": sum(o.cls.value == "prop" for o in seq.annotations.objects),
            "n_processed": len(res.view_ids), "regions": regions, "given_poses": given_poses,
            "seconds": seconds, "cpu_seconds": cpu, "traced_peak_mib": peaks, "maxrss_mib": maxrss_mib(),
            "peak_rss_after_stage_mib": hwm,
            "load_average_end": os.getloadavg()[0]}


def _stage_of(label: str) -> str:
    """The stage a pipeline progress label closes ("view X left out" comes from screening/registration)."""
    if label.endswith("left out"):
        return "registration"
    return "per_view" if label.startswith("view") else label


def measure_classifier_calls(path: Path) -> dict:
    """Support-classifier calls on view 0 (ground-truth regions): hierarchical from each prop vs all pairs."""
    from supportmap.datasets.native import read_sequence
    from supportmap.datasets.types import StructureClass
    from supportmap.inference.regions import compute_regions
    from supportmap.inference.support import infer_support_calls

    seq = read_sequence(path)
    view = seq.views[0]
    up = None if view.pose is None else view.pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    regions = compute_regions(view, view.labels, up=up)
    cls = {o.id: o.cls for o in seq.annotations.objects}
    classes = {i: cls.get(i, StructureClass.PROP) for i in regions}
    props = [i for i, c in classes.items() if c == StructureClass.PROP]
    hier = [infer_support_calls(regions, classes, "hierarchical", target=t)[1] for t in props]
    _, allpairs = infer_support_calls(regions, classes, "hierarchical", target=None)
    return {"scene": path.name, "n_regions": len(regions), "n_props": len(props),
            "hierarchical_mean": float(np.mean(hier)) if hier else 0.0, "hierarchical_max": max(hier, default=0),
            "all_pairs": int(allpairs)}


def sim3_ate(est: list, gt: list) -> float:
    """ATE RMSE after a similarity (scale) alignment, for scale-free structure from motion."""
    idx = [k for k, (a, b) in enumerate(zip(est, gt)) if a is not None and b is not None]
    if len(idx) < 3:
        return float("nan")
    x = np.array([est[k][:3, 3] for k in idx])
    y = np.array([gt[k][:3, 3] for k in idx])
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    u, d, vt = np.linalg.svd(yc.T @ xc / len(idx))
    s_ = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_[2, 2] = -1
    r = u @ s_ @ vt
    c = np.trace(np.diag(d) @ s_) / xc.var(0).sum()
    err = (c * xc @ r.T) - yc
    return float(np.sqrt((err ** 2).sum(1).mean()))


def open3d_multiway(views: list, voxel: float = 0.05, seed: int = 0) -> list:
    """Open3D's multiway-registration recipe with FPFH + RANSAC initialisation (tools/bench_registration.py)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_registration import open3d_multiway as recipe

    return recipe(views, voxel=voxel, seed=seed)


def pycolmap_sfm(views: list, seed: int = 0) -> list:
    """pycolmap incremental structure from motion on the colour images (known pinhole intrinsics)."""
    import tempfile

    import cv2
    import pycolmap

    try:  # the project's own backend when it exists
        from supportmap.registration.sequence import register_sequence
        import supportmap.registration.colmap  # noqa: F401

        return list(register_sequence(views, False, backend="colmap", seed=seed).poses)
    except ImportError:
        pass
    k = views[0].intrinsics
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "images").mkdir()
        names = [f"{i:06d}.png" for i in range(len(views))]
        for name, v in zip(names, views):
            cv2.imwrite(str(tmp / "images" / name), cv2.cvtColor(v.color, cv2.COLOR_RGB2BGR))
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{k.fx},{k.fy},{k.cx},{k.cy}"
        db = tmp / "database.db"
        pycolmap.extract_features(db, tmp / "images", camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  device=pycolmap.Device.cpu)
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
        maps = pycolmap.incremental_mapping(db, tmp / "images", tmp / "sparse")
        if not maps:
            return [None] * len(views)
        rec = max(maps.values(), key=lambda r: r.num_reg_images())
        poses: list = [None] * len(views)
        for img in rec.images.values():
            if img.has_pose:
                m = np.eye(4)
                m[:3, :] = img.cam_from_world().inverse().matrix()
                poses[names.index(img.name)] = m
        return poses


def measure_registration(path: Path) -> dict:
    """Our registration, Open3D's multiway recipe and pycolmap SfM on the same views: seconds and ATE."""
    from supportmap.datasets.native import read_sequence
    from supportmap.registration.metrics import ate_rmse
    from supportmap.registration.sequence import register_sequence

    seq = read_sequence(path, load_labels=False)
    gt = [v.pose for v in seq.views]
    stripped = [type(v)(v.color, v.depth, v.intrinsics, None, None, v.name) for v in seq.views]
    out = {"scene": path.name, "n_views": len(seq)}
    for name, fn in (("supportmap sift-icp", lambda: register_sequence(stripped, seq.circular).poses),
                     ("open3d multiway", lambda: open3d_multiway(stripped)),
                     ("pycolmap sfm", lambda: pycolmap_sfm(stripped))):
        t, c = time.perf_counter(), cpu_seconds()
        try:
            poses = list(fn())
            dt = time.perf_counter() - t
            n_reg = sum(p is not None for p in poses)
            ate = ate_rmse(poses, gt) if name != "pycolmap sfm" else sim3_ate(poses, gt)
            out[name] = {"seconds": dt, "cpu_seconds": cpu_seconds() - c,
                         "ate": ate if n_reg >= 2 else float("nan"), "registered": n_reg}
        except Exception as exc:  # noqa: BLE001 - a reference that fails is reported, not fatal
            out[name] = {"error": f"{type(exc).__name__}: {exc}", "seconds": time.perf_counter() - t}
    out["maxrss_mib"] = maxrss_mib()
    out["load_average_end"] = os.getloadavg()[0]
    return out


def _one(kind: str, path: str, regions: str, given_poses: bool = False) -> dict:
    if kind == "pipeline":
        return measure_pipeline(Path(path), regions, given_poses=given_poses)
    if kind == "memory":
        return measure_pipeline(Path(path), regions, stage_memory=False, given_poses=given_poses)
    if kind == "calls":
        return measure_classifier_calls(Path(path))
    if kind == "registration":
        return measure_registration(Path(path))
    raise ValueError(kind)


def run_sub(kind: str, path: Path, regions: str = "segment", timeout: float = 3600, given_poses: bool = False) -> dict:
    """Measure one configuration in a fresh interpreter; the error is recorded when it fails."""
    cmd = [sys.executable, __file__, "--one", kind, str(path), "--regions", regions] + \
        (["--given-poses"] if given_poses else [])
    t = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"scene": path.name, "error": f"timed out after {timeout:.0f} s"}
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"scene": path.name, "error": tail[0], "seconds": time.perf_counter() - t}
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------- tables

STAGES = ("imports", "load", "registration", "per_view", "segmentation", "inference", "mapping", "fusion", "order", "map", "overlays", "report", "writing",
          "end_to_end")


def _f(x, fmt="{:.2f}") -> str:
    return "—" if x is None or (isinstance(x, float) and np.isnan(x)) else fmt.format(x)


def markdown(data: dict) -> str:
    """The benchmark tables as markdown."""
    m = data["machine"]
    lines = ["# supportmap benchmark", "", f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gib']:.1f} GiB, "
             f"{m['platform']}, Python {m['python']}, load average {m.get('load_average_at_start', 0):.1f} at start "
             f"(other work shares the machine: wall seconds are upper bounds; CPU seconds, user + system of the "
             f"measuring process and its children, are the load-independent figure; 'load avg' columns are the "
             f"1-minute load average when each run ended; 'segmentation' and 'inference' are the two steps of "
             f"'per_view', summed over the views, which run on 2 threads). Command: `{data['command']}`", ""]
    for key, title in (("views", "Views sweep (seconds per stage)"), ("objects", "Objects sweep (seconds per stage)")):
        lines += [f"## {title}", "", "| scene | views (processed) | objects (props) | " + " | ".join(STAGES) +
                  " | CPU s end to end | CPU s per stage | traced peak MiB | maxrss MiB | load avg |",
                  "|" + "---|" * (len(STAGES) + 8)]
        for r in data.get(key, []):
            if "error" in r:
                lines.append(f"| {r['scene']} | error: {r['error']} |")
                continue
            s, c = r["seconds"], r.get("cpu_seconds", {})
            per = ", ".join(f"{k} {v:.1f}" for k, v in c.items() if k != "end_to_end")
            lines.append(f"| {r['scene']} | {r['n_views']} ({r.get('n_processed', '?')}) | {r['n_objects']} "
                         f"({r.get('n_props', '?')}) | " +
                         " | ".join(_f(s.get(k)) for k in STAGES) +
                         f" | {_f(c.get('end_to_end'))} | {per} "
                         f"| {_f(max(r['traced_peak_mib'].values(), default=None), '{:.0f}')} | "
                         f"{_f(r['maxrss_mib'], '{:.0f}')} | {_f(r.get('load_average_end'), '{:.1f}')} |")
        lines.append("")
    lines += ["## Support-classifier calls (view 0, ground-truth regions)", "",
              "| scene | regions | props | hierarchical (mean per target) | hierarchical (max) | all pairs |",
              "|---|---|---|---|---|---|"]
    for r in data.get("calls", []):
        lines.append(f"| {r['scene']} | error: {r['error']} |" if "error" in r else
                     f"| {r['scene']} | {r['n_regions']} | {r['n_props']} | {r['hierarchical_mean']:.1f} | "
                     f"{r['hierarchical_max']} | {r['all_pairs']} |")
    lines += ["", "## Registration: ours vs Open3D multiway recipe vs pycolmap SfM (wall s / CPU s / ATE m)", "",
              "| scene | views | supportmap sift-icp | open3d multiway | pycolmap sfm (sim3 ATE) | load avg |",
              "|---|---|---|---|---|---|"]
    for r in data.get("registration", []):
        if "error" in r:
            lines.append(f"| {r['scene']} | error: {r['error']} |")
            continue
        cells = []
        for k in ("supportmap sift-icp", "open3d multiway", "pycolmap sfm"):
            v = r.get(k, {})
            cells.append(f"error: {v['error'][:60]}" if "error" in v else
                         f"{_f(v.get('seconds'))} s / {_f(v.get('cpu_seconds'))} s / {_f(v.get('ate'), '{:.3f}')} m "
                         f"({v.get('registered')} reg.)")
        lines.append(f"| {r['scene']} | {r['n_views']} | " + " | ".join(cells) +
                     f" | {_f(r.get('load_average_end'), '{:.1f}')} |")
    lines += ["", "## Peak memory against the number of views (target < 2 GiB at 200 views)", "",
              "| scene | views (processed) | poses | end to end wall s | CPU s | maxrss MiB | "
              "peak RSS MiB after load / per view / mapping / outputs / writing | load avg |",
              "|---|---|---|---|---|---|---|---|"]
    for r in data.get("memory", []):
        lines.append(f"| {r['scene']} | error: {r['error']} |" if "error" in r else
                     f"| {r['scene']} | {r['n_views']} ({r.get('n_processed', '?')}) | "
                     f"{'given' if r.get('given_poses') else 'registered'} | {_f(r['seconds']['end_to_end'])} | "
                     f"{_f(r.get('cpu_seconds', {}).get('end_to_end'))} | {_f(r['maxrss_mib'], '{:.0f}')} | "
                     + " / ".join(_f(r.get("peak_rss_after_stage_mib", {}).get(k), "{:.0f}")
                                  for k in ("load", "per_view", "mapping", "outputs", "writing")) +
                     f" | {_f(r.get('load_average_end'), '{:.1f}')} |")
    return "\n".join(lines) + "\n"


def merge_runs(parts: list[dict]) -> dict:
    """One result from several runs: their sections side by side, their commands joined."""
    out = {"machine": dict(parts[0]["machine"]), "command": "`; `".join(p["command"] for p in parts)}
    out["machine"]["load_average_at_start"] = max(p["machine"].get("load_average_at_start", 0.0) for p in parts)
    for part in parts:
        for key in ("views", "objects", "calls", "registration", "memory"):
            if key in part:
                out[key] = part[key]
    return out


def machine() -> dict:
    """CPU, cores and memory of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1024 ** 3
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": mem, "platform": platform.platform(),
            "python": platform.python_version(), "load_average_at_start": os.getloadavg()[0]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/bench"))
    ap.add_argument("--quick", action="store_true", help="a small subset (4 and 8 views, 5 and 10 objects)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--regions", default="segment", choices=("segment", "labels"))
    ap.add_argument("--only", nargs="*", default=None, help="sections: views objects calls registration memory")
    ap.add_argument("--models", type=Path, default=None, help="folder of trained .npz models to use instead of "
                    "the shipped inference/models")
    ap.add_argument("--given-poses", action="store_true", help="views and objects sweeps take poses.txt instead "
                    "of registering (the memory sweep always runs given poses, plus registered runs)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=N,N",
                    help="override a sweep of the plan, e.g. views=4,8 memory_views=200")
    ap.add_argument("--merge", nargs="+", type=Path, default=None, metavar="DIR",
                    help="combine the bench.json of earlier (e.g. parallel --only) runs into --out")
    ap.add_argument("--one", nargs=2, metavar=("KIND", "SCENE"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.merge:
        merged = merge_runs([json.loads((d / "bench.json").read_text()) for d in args.merge])
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "bench.json").write_text(json.dumps(merged, indent=1, default=str) + "\n")
        (args.out / "bench.md").write_text(markdown(merged))
        print(markdown(merged))
        return 0
    if args.models is not None:
        os.environ["SUPPORTMAP_BENCH_MODELS"] = str(args.models.resolve())
    if os.environ.get("SUPPORTMAP_BENCH_MODELS"):
        import supportmap.inference.merge as merge
        import supportmap.inference.structure as structure

        structure.MODELS = Path(os.environ["SUPPORTMAP_BENCH_MODELS"])
        merge.MODEL_PATH = structure.MODELS / "segmentation_merge.npz"
    if args.one:
        print(json.dumps(_one(args.one[0], args.one[1], args.regions, args.given_poses)))
        return 0
    plan = dict(QUICK if args.quick else FULL)
    for item in args.set:
        key, _, values = item.partition("=")
        if key not in plan:
            ap.error(f"--set: unknown sweep {key!r} (one of {', '.join(plan)})")
        plan[key] = [int(x) for x in values.split(",") if x]
    only = set(args.only or ("views", "objects", "calls", "registration", "memory"))
    scenes_dir = args.out / "scenes"
    data = {"machine": machine(), "command": "python tools/bench.py " + " ".join(argv or sys.argv[1:]),
            "plan": plan, "regions": args.regions}

    def save() -> None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "bench.json").write_text(json.dumps(data, indent=1, default=str) + "\n")
        (args.out / "bench.md").write_text(markdown(data))

    def log(msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)

    def sweep(key: str, items: list, note: Callable[[object], str], measure: Callable[[object], dict]) -> None:
        """``data[key]``: one measurement per item, logged before and saved after each."""
        data[key] = []
        for item in items:
            log(note(item))
            data[key].append(measure(item))
            save()

    def pipeline(n_views: int, n_props: int) -> dict:
        return run_sub("pipeline", scene(scenes_dir, n_views, n_props, args.seed), args.regions,
                       given_poses=args.given_poses)

    if "views" in only:
        sweep("views", plan["views"], lambda n: f"views sweep: {n} views", lambda n: pipeline(n, VIEW_PROPS))
    if "objects" in only:
        sweep("objects", plan["objects"], lambda k: f"objects sweep: {k} props", lambda k: pipeline(OBJECT_VIEWS, k))
    if "calls" in only:
        data["calls"] = [run_sub("calls", scene(scenes_dir, OBJECT_VIEWS, k, args.seed)) for k in plan["objects"]]
        save()
    if "registration" in only:
        sweep("registration", plan["reg_views"], lambda n: f"registration references: {n} views",
              lambda n: run_sub("registration", scene(scenes_dir, n, VIEW_PROPS, args.seed)))
    if "memory" in only:
        runs = [(n, True) for n in plan["memory_views"]] + [(n, False) for n in plan["memory_registered_views"]]
        sweep("memory", runs, lambda r: f"memory: {r[0]} views, {'given' if r[1] else 'registered'} poses",
              lambda r: run_sub("memory", scene(scenes_dir, r[0], VIEW_PROPS, args.seed), args.regions,
                                given_poses=r[1]))
    save()
    print(markdown(data))
    return 0


if __name__ == "__main__":
    sys.exit(main())
