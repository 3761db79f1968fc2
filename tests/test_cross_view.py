"""Segmentation across views (multiview/cross_view.py) on ray-cast scenes of boxes on a floor.

Each scene is drawn here with exact depth (no sensor noise) from a few cameras around the boxes;
the per-view label images are written by hand so that one view holds the error under test.
"""

from __future__ import annotations

import numpy as np
import pytest

from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.types import CameraIntrinsics, View
from supportmap.multiview.cross_view import CrossViewSettings, consistent_segments, geometric_edges

W, H = 320, 240
K = CameraIntrinsics(width=W, height=H, fx=260.0, fy=260.0, cx=(W - 1) / 2.0, cy=(H - 1) / 2.0)


def look_at(azimuth_deg: float, elevation_deg: float, distance: float, target=(0.0, 0.0, 0.06)) -> np.ndarray:
    """Camera-to-world pose (x right, y down, z forward) of a camera looking at ``target``, +z up."""
    from supportmap.datasets.synthetic.render import look_at as pose_at

    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    target = np.asarray(target, float)
    centre = target + distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return pose_at(centre, target)


def render(pose: np.ndarray, boxes: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
    """Depth (metres along the optical axis) and object ids (0 floor, i+1 box i) seen from ``pose``.

    ``boxes``: axis-aligned (xmin, xmax, ymin, ymax, zmin, zmax) standing on the floor z = 0 (1.5 m wide).
    """
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, float)], axis=-1)
    rays = rays_cam @ pose[:3, :3].T            # world direction per pixel, camera z = 1
    origin = pose[:3, 3]
    t_best = np.full((H, W), np.inf)
    ids = np.full((H, W), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = -origin[2] / rays[..., 2]
        hit = origin[None, None, :2] + t_floor[..., None] * rays[..., :2]
        floor = (t_floor > 0) & (np.abs(hit) < 0.75).all(axis=-1)
        t_best[floor], ids[floor] = t_floor[floor], 0
        for i, box in enumerate(boxes):
            lo, hi = np.array(box[0::2]), np.array(box[1::2])
            t1, t2 = (lo - origin) / rays, (hi - origin) / rays
            t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
            t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
            got = (t_near <= t_far) & (t_near > 0) & (t_near < t_best)
            t_best[got], ids[got] = t_near[got], i + 1
    depth = np.where(ids >= 0, t_best, 0.0).astype(np.float32)   # rays_cam has z = 1: t is the depth
    return depth, ids


def make_view(pose: np.ndarray, boxes: list[tuple], name: str) -> tuple[View, np.ndarray]:
    depth, ids = render(pose, boxes)
    color = np.full((H, W, 3), 128, np.uint8)
    return View(color=color, depth=depth, intrinsics=K, pose=pose, name=name), ids


def truth_labels(ids: np.ndarray) -> np.ndarray:
    """Local labels equal to the true objects (1 floor, 2.. boxes), 0 where nothing was hit."""
    return np.where(ids >= 0, ids + 1, 0).astype(np.int32)


def regions_over(labels: np.ndarray, ids: np.ndarray, obj: int) -> dict[int, int]:
    """Regions covering at least 5% of object ``obj``'s pixels, with their pixel counts."""
    got = labels[ids == obj]
    vals, counts = np.unique(got[got > 0], return_counts=True)
    return {int(r): int(c) for r, c in zip(vals, counts) if c >= 0.05 * len(got)}


# two boxes touching along x = 0, front faces flush at y = -0.08; the right one is taller
TOUCHING = [(-0.16, 0.0, -0.08, 0.08, 0.0, 0.12), (0.0, 0.16, -0.08, 0.08, 0.0, 0.2)]


def test_touching_boxes_merged_in_one_view_are_cut_where_another_view_sees_them_apart():
    view_a, ids_a = make_view(look_at(-90, 35, 0.9), TOUCHING, "front")      # from -y: both front faces
    view_b, ids_b = make_view(look_at(180, 50, 0.9), TOUCHING, "left")       # from -x: the step between them
    view_c, ids_c = make_view(look_at(-135, 40, 0.95), TOUCHING, "front-left")
    lab_a = truth_labels(ids_a)
    lab_a[lab_a == 3] = 2          # view A's segmentation joined the two boxes
    labels = [lab_a, truth_labels(ids_b), truth_labels(ids_c)]
    joined = regions_over(lab_a, ids_a, 1)
    assert len(joined) == 1 and set(joined) == set(regions_over(lab_a, ids_a, 2))

    out = consistent_segments([view_a, view_b, view_c], labels, {"cut": True})

    left, right = regions_over(out[0], ids_a, 1), regions_over(out[0], ids_a, 2)
    main_left, main_right = max(left, key=left.get), max(right, key=right.get)
    assert main_left != main_right, "the joined boxes must come out as two regions in view A"
    # each box keeps most of its pixels in its own region
    assert left[main_left] >= 0.8 * np.sum(ids_a == 1) and right[main_right] >= 0.8 * np.sum(ids_a == 2)
    # the views that had them right keep them apart
    assert len(set(regions_over(out[1], ids_b, 1)) & set(regions_over(out[1], ids_b, 2))) == 0
    # without the cut step (the default) view A keeps its joined region
    kept = consistent_segments([view_a, view_b, view_c], labels)
    assert set(regions_over(kept[0], ids_a, 1)) == set(regions_over(kept[0], ids_a, 2))


ONE_BOX = [(-0.1, 0.1, -0.07, 0.07, 0.0, 0.16)]


def test_box_split_by_colour_in_one_view_is_merged_when_other_views_see_one_surface():
    poses = [look_at(-90, 35, 0.8), look_at(-40, 30, 0.85), look_at(-140, 40, 0.8)]
    made = [make_view(p, ONE_BOX, f"v{i}") for i, p in enumerate(poses)]
    views, ids = [m[0] for m in made], [m[1] for m in made]
    labels = [truth_labels(i) for i in ids]
    # view 0: a print's colour edge cuts the box at x = 0 (across its front face and its top)
    cols = np.nonzero(ids[0] == 1)[1]
    split = (ids[0] == 1) & (np.arange(W)[None, :] > np.median(cols))
    labels[0][split] = 3
    assert len(regions_over(labels[0], ids[0], 1)) == 2

    out = consistent_segments(views, labels)

    got = regions_over(out[0], ids[0], 1)
    assert len(got) == 1, f"the box should be one region in view 0, got {got}"
    assert next(iter(got.values())) >= 0.95 * np.sum(ids[0] == 1)
    # the floor stays its own region
    assert not set(got) & set(regions_over(out[0], ids[0], 0))


def test_two_separate_boxes_split_by_colour_stay_two_regions():
    boxes = [(-0.2, -0.06, -0.07, 0.07, 0.0, 0.14), (0.06, 0.2, -0.07, 0.07, 0.0, 0.14)]
    poses = [look_at(-90, 35, 0.9), look_at(-45, 30, 0.9), look_at(-135, 40, 0.9)]
    made = [make_view(p, boxes, f"v{i}") for i, p in enumerate(poses)]
    views, ids = [m[0] for m in made], [m[1] for m in made]
    out = consistent_segments(views, [truth_labels(i) for i in ids])
    for lab, i in zip(out, ids):
        assert set(regions_over(lab, i, 1)).isdisjoint(regions_over(lab, i, 2))
        assert len(regions_over(lab, i, 1)) == 1 and len(regions_over(lab, i, 2)) == 1


def test_output_is_renumbered_int32_with_the_input_shape():
    made = [make_view(look_at(a, 35, 0.9), ONE_BOX, f"v{i}") for i, a in enumerate((-90, -45))]
    views = [m[0] for m in made]
    labels = [truth_labels(m[1]) * 7 for m in made]      # ids 7, 14: not 1..n
    out = consistent_segments(views, labels)
    for lab, src in zip(out, labels):
        assert lab.dtype == np.int32 and lab.shape == src.shape
        assert sorted(np.unique(lab[lab > 0])) == list(range(1, int(lab.max()) + 1))
        assert np.array_equal(lab > 0, src > 0)


def test_steps_and_concave_creases_are_edges_but_a_flat_face_is_not():
    view, ids = make_view(look_at(-90, 35, 0.8), ONE_BOX, "v")
    f = 2
    from supportmap.multiview.cross_view import coarse_depth
    z = coarse_depth(view.depth, f)
    k = (K.fx / f, K.fy / f, (K.cx - 0.5) / f, (K.cy - 0.5) / f)
    edges = geometric_edges(z, k, CrossViewSettings())
    box = ids[::f, ::f][:z.shape[0], :z.shape[1]] == 1
    rows, cols = np.nonzero(box)
    core = np.zeros_like(box)      # the middle of the box's front face, away from any edge
    core[int(np.percentile(rows, 70)):int(np.percentile(rows, 85)), int(np.percentile(cols, 35)):
         int(np.percentile(cols, 65))] = True
    assert not edges[core & box].any()
    # the box's silhouette against the floor behind it is a step: most of its top rim is an edge
    top = rows.min()
    assert edges[top, cols[rows == top]].mean() > 0.5
    # where the front face meets the floor: a concave crease
    bottom = rows.max()
    mid = cols[rows == bottom]
    assert edges[bottom - 1:bottom + 3, mid.min() + 2:mid.max() - 2].any(axis=0).mean() > 0.5


def test_bad_input_raises_a_clear_error():
    made = [make_view(look_at(a, 35, 0.9), ONE_BOX, f"v{i}") for i, a in enumerate((-90, -45))]
    views = [m[0] for m in made]
    labels = [truth_labels(m[1]) for m in made]
    with pytest.raises(DataFormatError, match="label image is"):
        consistent_segments(views, [labels[0], labels[1][:-1]])
    posed, unposed = views[0], View(color=views[1].color, depth=views[1].depth, intrinsics=K, pose=None, name="v1")
    with pytest.raises(DataFormatError, match="needs registered views"):
        consistent_segments([posed, unposed], labels)
    with pytest.raises(DataFormatError, match="2 views but 1 label"):
        consistent_segments(views, labels[:1])
    with pytest.raises(DataFormatError, match="must be integer"):
        consistent_segments(views, [labels[0].astype(float), labels[1]])
    with pytest.raises(ValueError, match="unknown key"):
        consistent_segments(views, labels, {"no_such_setting": 1})


def test_pipeline_runs_the_step_when_configured(tmp_path):
    """segmentation.cross_view in a run: the per-view regions of a printed-props scene are merged (never split
    by the merge-only default), the changed views' support inferred again, and the result stays consistent."""
    from supportmap.config import load_config
    from supportmap.datasets.native import read_sequence
    from supportmap.datasets.synthetic import generate_sequence
    from supportmap.pipeline import run_pipeline

    seq = read_sequence(generate_sequence(tmp_path / "scene", seed=4101, n_views=5, n_props=6, templates=0,
                                          domain="printed"))
    runs = {}
    for on in (False, True):
        cfg = load_config(segmentation={"regions": "segment", "cross_view": on}, pipeline={"use_given_poses": True},
                          output={"map": False, "overlays": False, "report": False})
        runs[on] = run_pipeline(seq, cfg, cache_dir=tmp_path / "cache")
    before = [len(np.unique(r[r > 0])) for r in runs[False].regions]
    after = [len(np.unique(r[r > 0])) for r in runs[True].regions]
    # measured: [12, 12, 17, 15, 11] -> [11, 12, 17, 13, 10] regions per view, 27 -> 26 global regions
    assert all(a <= b for a, b in zip(after, before)) and sum(after) < sum(before), (before, after)
    assert "cross_view" in runs[True].timings and "cross_view" not in runs[False].timings
    ids = set(runs[True].region_ids)
    assert len(ids) <= len(runs[False].region_ids)
    for rel in runs[True].support["global"]:
        assert rel["supported"] in ids and rel["supporter"] in ids


def _bench():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("bench_cross_view",
                                                  Path(__file__).parents[1] / "tools" / "bench_cross_view.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _scored(single: int, objects: int, aware: int, matched: int = 10) -> dict:
    """One scene's stored score as tools/bench_cross_view.py keeps it (mapping share, Silberman counts)."""
    counts = {"num_match": matched, "correct_agnostic": aware, "correct_aware": aware, "num_missing": 0}
    return {"mapping": {"n_objects": objects, "single": single / objects},
            "support": {"counts": counts, "baseline_counts": dict(counts, correct_aware=0),
                        "prf": {"tp": 0, "n_true": 1, "n_pred": 1}}}


def test_leave_one_domain_out_choice_never_sees_the_held_out_domain():
    """The bench's LODO choice pools the other domains only: a setting that wins by far on one domain alone
    is chosen for the others but not when that domain is held out; ties go to the earlier (simpler) setting
    and are broken by type-aware accuracy."""
    bench = _bench()
    scored = {("off", "a"): [_scored(5, 10, 5)], ("off", "b"): [_scored(5, 10, 5)], ("off", "c"): [_scored(5, 10, 5)],
              ("on", "a"): [_scored(9, 10, 5)], ("on", "b"): [_scored(4, 10, 5)], ("on", "c"): [_scored(4, 10, 5)]}
    names = ["off", "on"]
    assert bench.choose_setting(scored, names, ["a", "b"])[0] == "on"      # 14 against 10 objects
    assert bench.choose_setting(scored, names, ["b", "c"])[0] == "off"     # a held out: 8 against 10
    best, t = bench.choose_setting(scored, names, ["b", "c"])
    assert t["single"] == 10 and t["objects"] == 20 and t["one_region"] == 0.5
    tie = {("off", "a"): [_scored(5, 10, 5)], ("on", "a"): [_scored(5, 10, 5)]}
    assert bench.choose_setting(tie, names, ["a"])[0] == "off"
    tie[("on", "a")] = [_scored(5, 10, 7)]
    assert bench.choose_setting(tie, names, ["a"])[0] == "on"


def test_failures_tell_fragments_from_a_split_across_views():
    """bench_cross_view --failures: an object held by one global region in every view, beside a small region
    of its own (a table's leg), is "fragments"; one held by different large regions in two views is "split
    across views"; two large regions in one view is "split in view"."""
    from types import SimpleNamespace

    bench = _bench()
    gt = np.zeros((40, 40), np.int32)
    gt[:, :20] = 3                                   # the table
    gt[:, 20:] = 5                                   # a box
    frag = np.where(gt == 3, 1, 2)
    frag[:6, 30:40] = 9                              # 60 px of the box on a region of their own in view 0
    seq = SimpleNamespace(views=[SimpleNamespace(labels=gt), SimpleNamespace(labels=gt)])

    def kinds(regions: list[np.ndarray]) -> dict:
        res = SimpleNamespace(view_ids=[0, 1], regions=regions)
        return {f["object"]: f for f in bench.failures(seq, res, {3: "table", 5: "box"})}

    got = kinds([frag, np.where(gt == 3, 1, 2)])
    assert set(got) == {5} and got[5]["kind"] == "fragments" and got[5]["fragment_px"] == 60
    got = kinds([np.where(gt == 3, 1, 2), np.where(gt == 3, 1, 7)])
    assert got[5]["kind"] == "split across views"
    half = np.where(gt == 3, 1, 2)
    half[20:, 20:] = 8                               # the box in two large pieces in view 0
    assert kinds([half, np.where(gt == 3, 1, 2)])[5]["kind"] == "split in view"
