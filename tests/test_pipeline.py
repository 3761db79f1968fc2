"""The full pipeline: pieces on hand-made data, then end to end on a generated circular scene."""

from __future__ import annotations

import numpy as np
import pytest

from supportmap.config import OutputConfig, load_config
from supportmap.datasets.errors import ConfigError
from supportmap.datasets.types import SupportRelation, SupportType
from supportmap.evaluation.metrics import majority_labels
from supportmap.datasets.labels import local_labels
from supportmap.multiview.global_regions import to_global
from supportmap.stages import Cache
from supportmap.results import read_results, write_results

FORMAT_FILES = ("poses.txt", "map.ply", "map_points.ply", "region_table.csv", "support.json", "order.json",
                "report.html", "config.yaml")


# ---------------------------------------------------------------- pieces

def test_local_labels_hide_global_ids():
    gt = np.zeros((20, 20), np.int32)
    gt[:10, :10] = 7
    gt[10:, :] = 42
    gt[:10, 10:] = 3
    gt[0, 19] = 99  # one pixel: below min_pixels
    a = local_labels(gt, seed=0, view=0, min_pixels=5)
    b = local_labels(gt, seed=0, view=1, min_pixels=5)
    assert sorted(np.unique(a)) == [0, 1, 2, 3] and a[0, 19] == 0
    # a bijection of the kept ids: same partition of the pixels
    for lab in (a, b):
        pairs = set(zip(gt[lab > 0].tolist(), lab[lab > 0].tolist()))
        assert len(pairs) == 3 and len({p[0] for p in pairs}) == 3 and len({p[1] for p in pairs}) == 3
    np.testing.assert_array_equal(a, local_labels(gt, seed=0, view=0, min_pixels=5))   # deterministic
    shuffles = {tuple(local_labels(gt, seed=0, view=v, min_pixels=5)[[0, 10, 0], [0, 0, 10]]) for v in range(8)}
    assert len(shuffles) > 1                                                      # differs between views


def test_relations_relabelled_through_table():
    luts = [np.array([0, 8, 5]), np.array([0, 9, 0, 8])]    # local id -> global id, per view
    rels = [SupportRelation(2, 1, SupportType.BELOW), SupportRelation(1, 0, SupportType.BELOW),
            SupportRelation(2, 2, SupportType.SIDE)]
    assert to_global(rels, luts[0]) == [SupportRelation(5, 8, SupportType.BELOW)]
    assert to_global([SupportRelation(3, 1, SupportType.SIDE), SupportRelation(2, 1, SupportType.SIDE)],
                      luts[1]) == [SupportRelation(8, 9, SupportType.SIDE)]


def test_cache_round_trip_and_no_read_without_resume(tmp_path):
    c = Cache(tmp_path / "c")
    assert c.load("k") is None and c.misses == 1
    c.store("k", {"labels": np.arange(6, dtype=np.uint16).reshape(2, 3)}, {"relations": [1]})
    arrays, info = c.load("k")
    assert c.hits == 1 and info == {"relations": [1]} and arrays["labels"][1, 2] == 5
    assert Cache(tmp_path / "c", read=False).load("k") is None
    assert not list((tmp_path / "c").glob(".*"))       # no temporary files left


# ---------------------------------------------------------------- end to end

def _global_of(res, seq, obj: int) -> int:
    """The global region covering most pixels of ground-truth object ``obj`` over all views."""
    votes = np.zeros(max(res.region_ids) + 1, np.int64)
    for i, reg in zip(res.view_ids, res.regions):
        m = (seq.views[i].labels == obj) & (reg > 0)
        votes += np.bincount(reg[m], minlength=len(votes))
    return int(np.argmax(votes))


def _truth_of(res, seq) -> dict[int, int]:
    """Global region -> the ground-truth object most of its pixels cover."""
    return majority_labels(res.regions, [seq.views[i].labels for i in res.view_ids])


@pytest.fixture(scope="module")
def labelled_run(circular_scene, tmp_path_factory):
    from supportmap.datasets.native import read_sequence
    from supportmap.pipeline import run_pipeline

    seq = read_sequence(circular_scene)
    # Given poses: this run checks the pipeline around registration (registration has its own tests).
    cfg = load_config(segmentation={"regions": "labels"}, pipeline={"use_given_poses": True})
    cache = tmp_path_factory.mktemp("cache")
    calls: list[str] = []
    res = run_pipeline(seq, cfg, progress=calls.append, cache_dir=cache)
    out = write_results(tmp_path_factory.mktemp("out") / "out", res)
    return seq, cfg, cache, res, out, calls


def test_full_pipeline_writes_every_format_file(labelled_run):
    seq, _, _, res, out, calls = labelled_run
    for name in FORMAT_FILES:
        assert (out / name).is_file(), name
    n = len(seq)
    assert len(list((out / "regions").glob("*.png"))) == n and len(list((out / "overlays").glob("*.png"))) == n
    from supportmap.pipeline import n_steps

    assert len(calls) == n_steps(n)
    back = read_results(out)
    assert back.view_ids == list(range(n)) and back.support == res.support and back.orders == res.orders
    assert all(p is not None for p in back.poses) and len(back.map_points) > 1000
    ids = set(back.region_ids)
    for rel in back.support["global"]:
        assert {rel["supported"], rel["supporter"]} <= ids and rel["type"] in ("below", "side", "containment")
        assert rel["frequency"] >= 1
    assert {r["id"] for r in back.support["regions"]} == ids
    assert [v["view"] for v in back.support["views"]] == list(range(n))
    assert "resolution" in back.support
    for c, g in enumerate(back.region_ids):   # T_R agrees with the region images
        for v, reg in enumerate(back.regions):
            assert (back.table[v, c] > 0) == bool((reg == g).any())


def test_known_order_recovered(labelled_run):
    seq, _, _, res, _, _ = labelled_run
    ann = seq.annotations
    targets = [t for t, rm in sorted(ann.must_remove.items()) if rm]
    assert targets, "the generated scene should have a target with something on it"
    truth = _truth_of(res, seq)
    by_target = {o["target"]: o for o in res.orders}
    got = {}
    for obj in targets:
        g = _global_of(res, seq, obj)
        assert g in by_target, f"no order for the region of object {obj}"
        got[obj] = [truth[r] for r in by_target[g]["order"]]
    # the deepest pile: exactly the known order, top first
    deepest = max(targets, key=lambda t: (len(ann.must_remove[t]), -t))
    assert len(ann.must_remove[deepest]) >= 2
    assert got[deepest] == ann.must_remove[deepest], (deepest, got[deepest])
    # every target: the right objects (measured 8 of 8; README: 102 of 102 on ground-truth regions),
    # and never against the known precedence
    right = [t for t in targets if sorted(got[t]) == sorted(ann.must_remove[t])]
    assert len(targets) >= 6 and len(right) == len(targets), {t: (got[t], ann.must_remove[t]) for t in targets}
    for order in got.values():
        pos = {o: k for k, o in enumerate(order)}
        for a, b in ann.precedence:
            if a in pos and b in pos:
                assert pos[a] < pos[b]


def test_projection_marks_visibility(labelled_run):
    _, _, _, res, _, _ = labelled_run
    for o in res.orders:
        assert [pv["view"] for pv in o["per_view"]] == res.view_ids
        for pv in o["per_view"]:
            reg = res.regions[res.view_ids.index(pv["view"])]
            assert [s["region"] for s in pv["steps"]] == o["order"]
            for s in pv["steps"]:
                assert s["visible"] == bool((reg == s["region"]).any())


def test_resume_reuses_cache(labelled_run):
    from supportmap.pipeline import run_pipeline

    seq, cfg, cache, res, _, _ = labelled_run
    cfg = cfg.model_copy(update={"output": OutputConfig(map=False, overlays=False, report=False)})
    assert res.cache == {"hits": 0, "misses": len(seq)}
    again = run_pipeline(seq, cfg, views=[0, 1, 2], cache_dir=cache, resume=True)
    assert again.cache == {"hits": 3, "misses": 0}
    for k in range(3):   # the cached per-view regions come back exactly (same local ids, same partition)
        pairs = np.unique(again.regions[k].astype(np.int64).ravel() * 65536 + res.regions[k].ravel())
        a, b = np.divmod(pairs, 65536)
        assert len(np.unique(a)) == len(pairs) == len(np.unique(b)) and len(pairs) > 5
    fresh = run_pipeline(seq, cfg, views=[0], cache_dir=cache, resume=False)   # written, not read
    assert fresh.cache == {"hits": 0, "misses": 1}
    other = run_pipeline(seq, load_config(segmentation={"regions": "labels", "min_region_pixels": 150},
                                          pipeline={"use_given_poses": True}, output={"map": False}),
                         views=[0, 1], cache_dir=cache, resume=True)   # another config: entries miss
    assert other.cache == {"hits": 0, "misses": 2}


def test_single_view(circular_scene, tmp_path):
    from supportmap.datasets.native import read_sequence
    from supportmap.pipeline import run_pipeline

    seq = read_sequence(circular_scene)
    cfg = load_config(segmentation={"regions": "labels"})   # registered: identity + gravity from the plane
    res = run_pipeline(seq, cfg, views=[2], cache_dir=tmp_path / "cache")
    assert res.view_ids == [2] and res.table.shape == (1, len(res.region_ids))
    assert res.registration == [] and res.cache == {"hits": 0, "misses": 2}
    again = run_pipeline(seq, cfg, views=[2], cache_dir=tmp_path / "cache")
    assert again.cache == {"hits": 2, "misses": 0}                    # registration and the view reused
    np.testing.assert_allclose(again.poses[0], res.poses[0])
    up = res.poses[0][:3, :3].T @ np.array([0.0, 0.0, 1.0])   # world up seen from the camera: image-up-ish
    assert up[1] < -0.3
    out = write_results(tmp_path / "one", res)
    back = read_results(out)
    assert back.view_ids == [2] and (out / "regions" / "000002.png").is_file()
    assert all(s["visible"] for o in back.orders for pv in o["per_view"] for s in pv["steps"])


def test_bad_views_and_targets(circular_scene):
    from supportmap.datasets.native import read_sequence
    from supportmap.pipeline import PixelTarget, run_pipeline

    seq = read_sequence(circular_scene)
    cfg = load_config(segmentation={"regions": "labels"}, pipeline={"use_given_poses": True})
    with pytest.raises(ConfigError, match="--views"):
        run_pipeline(seq, cfg, views=[0, 99])
    with pytest.raises(ConfigError, match="outside"):
        run_pipeline(seq, cfg, views=[0], targets=[PixelTarget(0, 5000, 3)])
    with pytest.raises(ConfigError, match="not among the processed views"):
        run_pipeline(seq, cfg, views=[0], targets=[PixelTarget(4, 5, 3)])
    with pytest.raises(ConfigError, match="not a global region"):
        run_pipeline(seq, cfg, views=[0], targets=[987])


def test_cli_run_pixel_target_and_interrupt(circular_scene, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from supportmap.cli import app
    from supportmap.datasets.native import read_sequence

    seq = read_sequence(circular_scene)
    obj = next(t for t, rm in sorted(seq.annotations.must_remove.items()) if rm)
    v, u = np.argwhere(seq.views[1].labels == obj)[len(np.argwhere(seq.views[1].labels == obj)) // 2]
    out = tmp_path / "res"
    cfg = tmp_path / "given.yaml"
    cfg.write_text("pipeline:\n  use_given_poses: true\noutput:\n  map: false\n")
    r = CliRunner().invoke(app, ["-q", "run", str(circular_scene), "--out", str(out), "--regions", "labels",
                                 "--views", "0-2", "--target-pixel", f"1,{u},{v}", "--config", str(cfg)])
    assert r.exit_code == 0, r.output
    assert f"report: {out / 'report.html'}" in r.output
    back = read_results(out)
    assert back.view_ids == [0, 1, 2] and len(back.orders) == 1
    assert back.orders[0]["target"] == int(back.regions[1][v, u])
    before = (out / "order.json").read_text()

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("supportmap.pipeline.run_pipeline", boom)
    r = CliRunner().invoke(app, ["run", str(circular_scene), "--out", str(out), "--regions", "labels"])
    assert r.exit_code == 130 and "untouched" in r.output
    assert (out / "order.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != ".res.cache") == ["given.yaml", "res"]


def test_sigterm_mid_run_keeps_out_and_resume_continues(circular_scene, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "res"
    out.mkdir()
    (out / "support.json").write_text('{"earlier": "result"}')   # an earlier result folder (only ours is replaced)
    cache = tmp_path / ".res.cache"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("pipeline:\n  use_given_poses: true\nsegmentation:\n  min_region_pixels: 190\n")
    cmd = [sys.executable, "-m", "supportmap.cli", "-q", "run", str(circular_scene), "--out", str(out),
           "--regions", "labels", "--config", str(cfg), "--views", "0-2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180
    while not list(cache.glob("view-*.json")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "untouched" in err
    assert sorted(p.name for p in out.iterdir()) == ["support.json"]        # the earlier OUT survives
    assert (out / "support.json").read_text() == '{"earlier": "result"}'
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]         # no temporary folder left
    done = len(list(cache.glob("view-*.json")))
    assert done >= 1
    r = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    back = read_results(out)
    assert back.cache["hits"] >= done and back.cache["hits"] + back.cache["misses"] == 3
    assert "earlier" not in (out / "support.json").read_text()


def test_template_target(circular_scene, tmp_path):
    from supportmap.datasets.native import read_sequence
    from supportmap.pipeline import TemplateTarget, run_pipeline

    seq = read_sequence(circular_scene)
    ann = seq.annotations
    props = [o.id for o in ann.objects if o.cls.value == "prop"]
    by_size = sorted(props, key=lambda t: (-int((seq.views[1].labels == t).sum()), t))   # as seen in view 1
    cfg = load_config(segmentation={"regions": "labels"}, pipeline={"use_given_poses": True},
                      output={"map": False, "overlays": False, "report": False})
    # the templates: the generator's renderings of each prop alone from viewpoints of its own (templates/),
    # not pixels of the processed views; the largest prop and a mid-sized one (2246 px in view 1)
    objs = [by_size[0], by_size[2]]
    assert all((circular_scene / "templates" / str(o)).is_dir() for o in objs)
    res = run_pipeline(seq, cfg, views=[0, 1], targets=[TemplateTarget(circular_scene / "templates" / str(o))
                                                        for o in objs])
    truth = _truth_of(res, seq)
    assert [truth[o["target"]] for o in res.orders] == objs
    (tmp_path / "empty").mkdir()
    from supportmap.datasets.errors import DataFormatError

    with pytest.raises(DataFormatError, match="no template images"):
        run_pipeline(seq, cfg, views=[0], targets=[TemplateTarget(tmp_path / "empty")])


def test_segmented_regions_single_view(circular_scene):
    from supportmap.datasets.native import read_sequence
    from supportmap.pipeline import run_pipeline

    seq = read_sequence(circular_scene)
    cfg = load_config(segmentation={"regions": "segment"}, pipeline={"use_given_poses": True},
                      output={"map": False, "report": False})
    res = run_pipeline(seq, cfg, views=[1])
    ids = set(np.unique(res.regions[0]).tolist()) - {0}
    assert len(ids) >= 5 and ids <= set(res.region_ids)
    assert {r["id"] for r in res.support["regions"]} == set(res.region_ids)
    assert res.names == {}                     # names come only from ground-truth regions
    # segments follow the props (not the floor and table): per prop over 1000 pixels the best overlap
    # (Hoiem et al.) with a region; measured 8 props, mean 0.881, 7 of 8 with one region of its own
    # (IoU >= 0.8; the eighth, 0.54, is joined to its neighbour)
    from supportmap.inference.segmentation import best_overlap

    view = seq.views[1]
    props = {o.id for o in seq.annotations.objects if o.cls.value == "prop"}
    _, _, per = best_overlap(res.regions[0], view.labels, min_pixels=1000, valid=view.valid)
    iou = [per[p] for p in sorted(props & set(per))]
    assert len(iou) >= 7, per
    assert np.mean(iou) > 0.83 and np.mean(np.array(iou) >= 0.8) >= 0.74, per


def test_fusion_and_mapping_config_reach_their_stages(labelled_run):
    from supportmap.pipeline import run_pipeline

    seq, cfg, cache, res, _, _ = labelled_run
    off = {"map": False, "overlays": False, "report": False}

    def covis(r, a, b):
        ca, cb = r.region_ids.index(a), r.region_ids.index(b)
        return int(np.sum((r.table[:, ca] > 0) & (r.table[:, cb] > 0)))

    # the thesis' fusion keeps relations a minority of the co-visible views infer ...
    assert any(g["frequency"] < covis(res, g["supported"], g["supporter"]) for g in res.support["global"])
    strict = run_pipeline(seq, load_config(segmentation={"regions": "labels"}, pipeline={"use_given_poses": True},
                                           fusion={"min_covisible_share": 1.0, "side_share_factor": 1.0},
                                           output=off), cache_dir=cache)
    # ... with a share of 1 only pairs every co-visible view infers are left, and the drops are logged
    def inferred(r, a, b):  # views inferring the pair, any type
        return sum(any((x["supported"], x["supporter"]) == (a, b) for x in v["relations"]) for v in r.support["views"])

    assert strict.support["global"] and all(inferred(strict, g["supported"], g["supporter"]) == covis(
        strict, g["supported"], g["supporter"]) for g in strict.support["global"])
    assert any(e["rule"] == "rare" for e in strict.support["resolution"])
    # mapping thresholds come from the config: no region has enough evidence, so nothing is linked
    unlinked = run_pipeline(seq, load_config(segmentation={"regions": "labels"}, pipeline={"use_given_poses": True},
                                             mapping={"min_points": 10 ** 9, "nonadjacent": False}, output=off),
                            views=[0, 1], cache_dir=cache)
    assert len(unlinked.region_ids) == sum(len(np.unique(r[r > 0])) for r in unlinked.regions)
    assert (unlinked.table > 0).sum(axis=0).max() == 1


# ---------------------------------------------------------------- speed machinery keeps the answers

def _answers(res) -> tuple:
    return ([r.tolist() for r in res.regions], res.table.tolist(), res.region_ids, res.support, res.orders,
            [o.tolist() for o in res.overlays])


def test_per_view_threads_and_processes_match_serial(circular_scene):
    from supportmap.datasets.native import read_sequence
    from supportmap.pipeline import run_pipeline

    seq = read_sequence(circular_scene)
    base = {"pipeline": {"use_given_poses": True}, "output": {"map": False, "report": False}}
    runs = {}
    for mode in ("serial", "threads"):    # segmented regions: the threads share the segmentation's models
        cfg = load_config(**{**base, "pipeline": {**base["pipeline"], "per_view_workers": mode}})
        runs[mode] = run_pipeline(seq, cfg, views=[0, 1, 2])
    assert runs["serial"].support["global"] and runs["serial"].orders
    assert _answers(runs["threads"]) == _answers(runs["serial"])
    # worker processes (spawned: each imports the stages again) on two views with ground-truth regions
    lab = {**base, "segmentation": {"regions": "labels"}}
    serial = run_pipeline(seq, load_config(**lab), views=[0, 1])
    procs = run_pipeline(seq, load_config(**{**lab, "pipeline": {"use_given_poses": True,
                                                                  "per_view_workers": "processes"}}), views=[0, 1])
    assert _answers(procs) == _answers(serial) and len(serial.region_ids) > 3


def test_threaded_run_caches_every_view_and_resumes(circular_scene, tmp_path):
    from supportmap.datasets.native import read_sequence
    from supportmap.pipeline import run_pipeline

    seq = read_sequence(circular_scene)
    cfg = load_config(segmentation={"regions": "labels"}, output={"map": False, "overlays": False, "report": False},
                      pipeline={"use_given_poses": True, "per_view_workers": "threads"})
    calls: list[str] = []
    first = run_pipeline(seq, cfg, views=[0, 1, 2, 3], cache_dir=tmp_path, resume=False, progress=calls.append)
    assert len(list(tmp_path.glob("view-*.npz"))) == 4 and not list(tmp_path.glob(".*"))
    assert [c for c in calls if c.startswith("view")] == [f"view {seq.views[i].name or i}" for i in range(4)]
    again = run_pipeline(seq, cfg, views=[0, 1, 2, 3], cache_dir=tmp_path, resume=True)
    assert again.cache == {"hits": 4, "misses": 0} and again.support == first.support


def test_open3d_loads_without_plotly_in_a_pipeline_process():
    import subprocess
    import sys

    code = ("import sys\nfrom supportmap.startup import skip_open3d_plotly\nskip_open3d_plotly()\n"
            "import open3d\nassert 'dash' not in sys.modules and 'plotly' not in sys.modules\n"
            "assert len(open3d.geometry.PointCloud(open3d.utility.Vector3dVector([[0.0, 0, 0]])).points) == 1\n"
            "try:\n    open3d.visualization.draw_plotly([])\nexcept ImportError:\n    print('stub')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "stub"
