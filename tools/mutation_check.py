"""Mutation check: break one core step at a time in a copy of the repository and see the tests fail.

Each mutation replaces one exact piece of text (a line or a function body) in one source file of a
fresh copy of the tree, then runs the fast subset of the test suite it names, with the copy's packages
imported (PYTHONPATH set to the copy, whose ``supportmap/`` gets symlinks to the sub-packages that
pyproject.toml maps from other folders: ``supportmap.registration`` = ``registration/``, ...).
A mutation is *caught* when that subset fails, *survived* when it passes. First the union of the
subsets runs on the unmutated copy, which must pass.

    .venv/bin/python tools/mutation_check.py --jobs 2        # every mutation, table at the end
    .venv/bin/python tools/mutation_check.py --list          # names, files and test subsets
    .venv/bin/python tools/mutation_check.py --dry-run       # does every mutation still apply to the code?
    .venv/bin/python tools/mutation_check.py --only kiss-noop photometric-noop --keep

Exit code 0 when every mutation is caught, 1 when one survives, 2 when a mutation does not apply,
errors (a collection error, a timeout) or the unmutated subsets fail.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    """One textual change of a core step and the tests that must catch it."""

    name: str
    path: str           # file, relative to the repository root
    old: str            # exact text, found once in the file
    new: str            # its replacement
    tests: tuple[str, ...]
    what: str


M = Mutation
MUTATIONS: list[Mutation] = [
    M("icp-noop", "registration/icp.py",
      "    return IcpResult(trans, fit, rmse, np.column_stack([si, ti]).astype(np.int64), it)",
      "    return IcpResult(np.asarray(init, dtype=np.float64).copy(), fit, rmse,\n"
      "                     np.column_stack([si, ti]).astype(np.int64), it)",
      ("tests/test_registration_icp.py::test_known_motion_recovered_on_a_corner",
       "tests/test_registration.py::test_pair_recovers_known_transform_on_a_warped_real_frame"),
      "point-to-plane ICP returns its start (the SIFT + RANSAC transform) unrefined"),
    M("icp-open3d-noop", "registration/pairwise.py",
      "            result = reg.registration_icp(source, target, dist, t, est, crit)",
      "            result = reg.registration_icp(source, target, dist, t, est, crit)\n"
      "            result.transformation = np.asarray(t)",
      ("tests/test_registration_icp.py::test_refine_icp_with_cached_target_matches_open3d",
       "tests/test_registration_icp.py::test_sequence_poses_match_open3d_solver"),
      "Open3D's ICP (icp_solver open3d) returns its start"),
    M("photometric-noop", "registration/photometric.py",
      "    return PhotometricResult(t, True, used, rmse)",
      "    return PhotometricResult(init, True, used, rmse)",
      ("tests/test_registration_photometric.py::test_perturbed_start_is_pulled_back_to_the_true_motion",),
      "sparse photometric refinement keeps the ICP transform (reports success)"),
    M("kiss-noop", "registration/kiss.py",
      "    return np.asarray(pose)",
      "    return np.asarray(init, dtype=np.float64)",
      ("tests/test_registration.py::test_kiss_icp_backend_registers_a_pair",),
      "kiss_refine returns its starting pose"),
    M("colmap-scale-unfixed", "registration/colmap.py",
      "    return float(np.median(ratios))",
      "    return 1.0",
      ("tests/test_backends.py",),
      "pycolmap poses left at the arbitrary SfM scale (no metric scale from depth)"),
    M("posegraph-skipped", "registration/posegraph.py",
      "    init = initial_poses(views, pairs, reference)\n    order = sorted(init)",
      "    return initial_poses(views, pairs, reference)\n    init = initial_poses(views, pairs, reference)\n"
      "    order = sorted(init)",
      ("tests/test_mutation_targets.py::test_pose_graph_spreads_a_loop_closure_error",),
      "pose graph not optimised: poses chained from the pairs' spanning tree"),
    M("loop-closure-dropped", "registration/sequence.py",
      "        pairs.append((n - 1, 0))",
      "        pass",
      ("tests/test_registration_synthetic.py::test_circular_sequence_closes_its_loop",),
      "a circular capture gets no last -> first pair (no loop closure)"),
    M("gravity-camera-up", "registration/gravity.py",
      "    g[:3, :3] = rotation_between(found.plane[:3], np.array([0.0, 0.0, 1.0]))",
      "    g[:3, :3] = rotation_between(camera_up_prior(poses), np.array([0.0, 0.0, 1.0]))",
      ("tests/test_registration_synthetic.py::test_gravity_puts_the_table_normal_at_plus_z",),
      "gravity fixed to the cameras' mean up direction, support plane ignored"),
    M("segmentation-no-merge", "inference/segmentation.py",
      "    model = model if model is not None else _default_model()",
      "    model = {}",
      ("tests/test_segmentation.py::test_generated_scene_overlap",
       "tests/test_segmentation.py::test_osd_clutter_overlap"),
      "segmentation without the learned merge step (over-segments kept)"),
    M("detection-drops-half", "inference/detection.py",
      "    if labels.shape != view.shape:\n        raise DataFormatError(view.name or \"view\"",
      "    if templates and int(np.asarray(templates[0])[::5, ::5].sum()) % 2:\n        return Detection(False)\n"
      "    if labels.shape != view.shape:\n        raise DataFormatError(view.name or \"view\"",
      ("tests/test_detection.py::test_generated_scene_detection",),
      "target detection reports 'not found' for about half the objects (by their first template's parity)"),
    M("feature-depth-boundary-zeroed", "inference/features.py",
      "        \"depth_boundary\": depth_boundary(ra, rb, beta1=beta1, beta2=beta2),",
      "        \"depth_boundary\": 0.0,",
      ("tests/test_support_methods.py",),
      "eq. 2.2 depth-boundary feature f_depth zeroed in every pair's feature vector"),
    M("feature-boundary-ratio-zeroed", "inference/features.py",
      "        \"boundary_ratio_ab\": boundary_ratio(ra, rb),\n        \"boundary_ratio_ba\": boundary_ratio(rb, ra),",
      "        \"boundary_ratio_ab\": 0.0,\n        \"boundary_ratio_ba\": 0.0,",
      ("tests/test_support_methods.py",),
      "eq. 2.3 boundary-ratio features f_br zeroed in every pair's feature vector"),
    M("feature-containment-zeroed", "inference/features.py",
      "        \"containment_ab\": containment(ra, rb),\n        \"containment_ba\": containment(rb, ra),",
      "        \"containment_ab\": 0.0,\n        \"containment_ba\": 0.0,",
      ("tests/test_support_methods.py",),
      "containment features zeroed in every pair's feature vector"),
    M("unmerge-stacked-noop", "multiview/unmerge.py",
      "    for _ in range(rounds):\n        members = region_members(table)",
      "    return table\n    for _ in range(rounds):\n        members = region_members(table)",
      ("tests/test_unmerge.py::test_stacked_boxes_split_and_merged_view_goes_to_nearest_part",),
      "split_stacked_regions leaves T_R unchanged"),
    M("unmerge-mixed-noop", "multiview/unmerge.py",
      "    members = region_members(table)\n    owner: dict[tuple[int, int], int] = {}   # (view, local)",
      "    return table\n    members = region_members(table)\n    owner: dict[tuple[int, int], int] = {}   # (view, local)",
      ("tests/test_unmerge.py::test_floor_and_table_split_into_two_global_regions",),
      "split_mixed_regions leaves T_R unchanged"),
    M("region-table-identity", "multiview/region_table.py",
      "    helpers = workers - 1 if workers > 1 and len(views) > 1 else 0",
      "    grid = np.zeros((len(labels), max(int(np.max(lab)) for lab in labels)), dtype=np.int32)\n"
      "    for v, lab in enumerate(labels):\n"
      "        for k in np.unique(lab[lab > 0]):\n"
      "            grid[v, k - 1] = k\n"
      "    return RegionTable(table=grid, aliases={}, log=[])",
      ("tests/test_mapping.py::test_table_over_six_views_meets_targets",),
      "T_R maps local id k of every view to global id k (no mapping across views)"),
    M("fusion-no-conflict-rules", "multiview/fusion.py",
      "    chosen, more = _resolve_types(freq)\n    entries += more\n"
      "    partial, more = _resolve_rivals(chosen, freq, margin, shares, keep_share)\n    entries += more",
      "    partial = {r: False for r in freq}",
      ("tests/test_fusion.py::test_rival_supporters_highest_frequency_kept",),
      "fusion without its conflict rules (type conflicts, rival supporters): every relation kept"),
    M("fusion-no-loop-breaking", "multiview/fusion.py",
      "    kept, broken = break_cycles(list(partial), weights=freq)",
      "    kept, broken = sorted(partial), []",
      ("tests/test_fusion.py",),
      "fusion keeps support loops"),
    M("projection-hidden-dropped", "multiview/projection.py",
      "            steps.append({\"region\": int(gid), \"local\": int(local), \"visible\": bool(shown)})",
      "            if shown:\n"
      "                steps.append({\"region\": int(gid), \"local\": int(local), \"visible\": True})",
      ("tests/test_projection.py",),
      "order projected to a view leaves out the objects it hides"),
    M("projection-all-visible", "multiview/projection.py",
      "            steps.append({\"region\": int(gid), \"local\": int(local), \"visible\": bool(shown)})",
      "            steps.append({\"region\": int(gid), \"local\": int(local), \"visible\": True})",
      ("tests/test_projection.py",),
      "order projected to a view marks hidden objects visible"),
    M("order-top-level-only", "inference/order.py",
      "    levels = [lvl for lvl in levels if lvl]\n    tree =",
      "    levels = [lvl for lvl in levels if lvl][-1:]\n    tree =",
      ("tests/test_order.py::test_fig_3_6_order_matches_thesis",),
      "support order keeps only the objects resting directly on the target"),
    M("nyu-floor-zero-based", "datasets/loaders/nyu.py",
      "                return k + 1",
      "                return k",
      ("tests/test_nyu_format.py::test_loader_reads_the_published_layout",),
      "NYU class ids read from `names` counted from 0"),
    M("nyu-images-transposed", "datasets/loaders/nyu.py",
      "np.transpose(mat[\"images\"][i], (2, 1, 0))",
      "np.transpose(mat[\"images\"][i], (1, 2, 0))",
      ("tests/test_nyu_format.py::test_loader_reads_the_published_layout",),
      "NYU images read with height and width swapped"),
    M("nyu-depth-millimetres", "datasets/loaders/nyu.py",
      "            depth = np.ascontiguousarray(mat[\"depths\"][i].T.astype(np.float32))",
      "            depth = np.ascontiguousarray(mat[\"depths\"][i].T.astype(np.float32)) / 1000.0",
      ("tests/test_nyu_format.py::test_loader_reads_the_published_layout",),
      "NYU depths taken as millimetres"),
    M("tum-depth-scale", "datasets/loaders/tum.py",
      "DEPTH_SCALE = 5000.0",
      "DEPTH_SCALE = 1000.0",
      ("tests/test_loaders_real.py::test_tum_association_intrinsics_and_depth",),
      "TUM depth PNGs read at the 7-Scenes scale (1 mm) instead of 1/5000 m"),
    M("dask-scheduler-ignored", "supportmap/evaluation/batch.py",
      "    if scheduler:\n",
      "    if False:\n",
      ("tests/test_cluster.py::test_real_pipeline_on_a_process_cluster",),
      "evaluation ignores the Dask scheduler and runs in local processes"),
]


# ---------------------------------------------------------------- the copy

def working_tree_files() -> list[str]:
    """Files of the working tree: tracked and untracked, not ignored (uncommitted edits included)."""
    out = subprocess.run(["git", "ls-files", "-z", "-co", "--exclude-standard"], cwd=REPO, check=True,
                         capture_output=True).stdout
    return [f for f in out.decode().split("\0") if f and not f.startswith(".venv/")]


def package_dirs() -> dict[str, str]:
    """pyproject.toml's package-dir mapping of sub-packages kept outside ``supportmap/``."""
    conf = tomllib.loads((REPO / "pyproject.toml").read_text())
    mapping = conf["tool"]["setuptools"].get("package-dir", {})
    return {pkg.split(".", 1)[1]: folder for pkg, folder in mapping.items()
            if pkg.startswith("supportmap.") and pkg.count(".") == 1}


def make_copy(dest: Path, rev: str | None) -> Path:
    """A copy of the tree at ``dest/main`` importable as ``supportmap`` (and ``dest/shared`` -> ../shared)."""
    root = dest / "main"
    root.mkdir(parents=True)
    if rev:
        archive = subprocess.run(["git", "archive", rev], cwd=REPO, check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(root)], input=archive, check=True)
    else:
        for f in working_tree_files():
            src = REPO / f
            if src.is_file():
                (root / f).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, root / f)
    shared = REPO.parent / "shared"
    if shared.exists():
        (dest / "shared").symlink_to(shared, target_is_directory=True)
    for sub, folder in package_dirs().items():
        link = root / "supportmap" / sub
        if not link.exists():
            link.symlink_to(Path("..") / folder, target_is_directory=True)
    return root


def env_for(root: Path) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(root), PYTHONDONTWRITEBYTECODE="1")
    env.pop("PYTEST_ADDOPTS", None)
    return env


def check_imports(root: Path) -> None:
    """Fail loudly unless every supportmap package is imported from the copy."""
    pkgs = ["supportmap"] + [f"supportmap.{s}" for s in package_dirs()]
    code = "import importlib, sys\nfor p in sys.argv[1:]:\n    print(importlib.import_module(p).__file__)"
    out = subprocess.run([sys.executable, "-c", code, *pkgs], cwd=root, env=env_for(root), check=True,
                         capture_output=True, text=True).stdout.split()
    outside = [f for f in out if not Path(f).resolve().is_relative_to(root.resolve())]
    if outside:
        raise SystemExit(f"the copy's packages are not the ones imported: {outside}")


def apply(root: Path, m: Mutation) -> None:
    """Replace ``m.old`` by ``m.new`` in the copy; the text must occur exactly once."""
    path = root / m.path
    text = path.read_text()
    n = text.count(m.old)
    if n != 1:
        raise ValueError(f"{m.path}: the text to replace occurs {n} times (expected once)")
    path.write_text(text.replace(m.old, m.new))


def run_tests(root: Path, tests: tuple[str, ...], timeout: float) -> tuple[int, str, float]:
    """(pytest exit code, its last lines, seconds) of ``tests`` in the copy; -1 on a timeout."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-o", "addopts=", *tests]
    t = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=root, env=env_for(root), capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return -1, f"timed out after {timeout:.0f} s", time.perf_counter() - t
    tail = [ln for ln in proc.stdout.splitlines() if ln.strip()][-6:]
    return proc.returncode, "\n".join(tail), time.perf_counter() - t


# ---------------------------------------------------------------- main

def check_one(m: Mutation, work: Path, rev: str | None, timeout: float) -> dict:
    root = make_copy(work / m.name, rev)
    try:
        apply(root, m)
    except ValueError as exc:
        return {"mutation": m, "result": "error", "detail": str(exc), "seconds": 0.0}
    rc, tail, secs = run_tests(root, m.tests, timeout)
    result = {0: "survived", 1: "caught"}.get(rc, "error")
    return {"mutation": m, "result": result, "detail": tail, "seconds": secs, "rc": rc}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run these mutations only")
    ap.add_argument("--list", action="store_true", help="list the mutations and exit")
    ap.add_argument("--dry-run", action="store_true", help="check that every mutation applies to the tree, run nothing")
    ap.add_argument("--rev", help="copy this git revision instead of the working tree")
    ap.add_argument("--jobs", type=int, default=1, help="mutations checked at once (default 1)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per test run (default 900)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the run of the unmutated subsets")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copies (their folder is printed)")
    ap.add_argument("--verbose", action="store_true", help="print pytest's last lines for every mutation")
    args = ap.parse_args(argv)

    chosen = MUTATIONS
    if args.only:
        unknown = sorted(set(args.only) - {m.name for m in MUTATIONS})
        if unknown:
            ap.error(f"unknown mutation(s): {', '.join(unknown)}")
        chosen = [m for m in MUTATIONS if m.name in args.only]
    if args.list:
        for m in chosen:
            print(f"{m.name:30s} {m.path:32s} {m.what}\n{'':30s} tests: {' '.join(m.tests)}")
        return 0

    if args.dry_run:
        with tempfile.TemporaryDirectory(prefix="supportmap-mutants-") as tmp:
            bad = 0
            for m in chosen:
                root = make_copy(Path(tmp) / m.name, args.rev)
                try:
                    apply(root, m)
                    print(f"{m.name:30s} applies")
                except ValueError as exc:
                    bad += 1
                    print(f"{m.name:30s} does not apply: {exc}")
        return 2 if bad else 0

    work = Path(tempfile.mkdtemp(prefix="supportmap-mutants-"))
    t0 = time.perf_counter()
    try:
        base = make_copy(work / "baseline", args.rev)
        check_imports(base)
        if not args.no_baseline:
            union = tuple(dict.fromkeys(t for m in chosen for t in m.tests))
            rc, tail, secs = run_tests(base, union, args.timeout)
            print(f"unmutated subsets: {'pass' if rc == 0 else 'FAIL'} ({secs:.0f} s)", flush=True)
            if rc != 0:
                print(tail)
                return 2
        rows = []
        with ThreadPoolExecutor(max(1, args.jobs)) as pool:
            for row in pool.map(lambda m: check_one(m, work, args.rev, args.timeout), chosen):
                m = row["mutation"]
                print(f"{m.name:30s} {row['result']:9s} {row['seconds']:6.0f} s", flush=True)
                if args.verbose or row["result"] != "caught":
                    print("    " + row["detail"].replace("\n", "\n    "))
                rows.append(row)
    finally:
        if args.keep:
            print(f"copies kept in {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)

    print(f"\n| mutation | file | what it breaks | tests run | result |\n|---|---|---|---|---|")
    for row in rows:
        m = row["mutation"]
        print(f"| {m.name} | {m.path} | {m.what} | {', '.join(t.split('::')[-1] for t in m.tests)} "
              f"| {row['result']} |")
    n = {k: sum(r["result"] == k for r in rows) for k in ("caught", "survived", "error")}
    print(f"\n{n['caught']} caught, {n['survived']} survived, {n['error']} errors "
          f"in {time.perf_counter() - t0:.0f} s")
    if n["error"]:
        return 2
    return 1 if n["survived"] else 0


if __name__ == "__main__":
    sys.exit(main())
