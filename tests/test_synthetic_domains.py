"""Generator domains: each writes a valid native scene with physics ground truth and really changes its property.

Measured on small images (320x240; the stereo comparison at each camera's own size) so the file runs
in about half a minute.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from supportmap.cli import app
from supportmap.datasets.errors import SupportMapError
from supportmap.datasets.native import read_sequence
from supportmap.datasets.synthetic import (
    DOMAINS, domain_seed, generate_dataset, generate_sequence, leave_one_domain_out, parse_domains, replay_order,
    resolve_domain, scene_seed,
)
from supportmap.datasets.synthetic.capture import sparse_poses
from supportmap.datasets.types import StructureClass

SMALL = (320, 240)
FLAT = ("book", "magazine", "plate")
FORMAT_KEYS = {"objects", "support", "must_remove", "precedence", "arrangements"}


def _state(path: Path) -> dict:
    return json.loads((path / "simulation.json").read_text())


def _check_valid(path: Path, aspects: list[str]) -> None:
    """Reads back natively, labels agree with scene.json, physics ground truth present, domain recorded."""
    seq = read_sequence(path)
    scene = json.loads((path / "scene.json").read_text())
    assert set(scene) <= FORMAT_KEYS
    ids = seq.annotations.ids
    props = {o.id for o in seq.annotations.objects if o.cls == StructureClass.PROP}
    seen = set()
    for v in seq.views:
        assert v.color.shape[:2] == v.depth.shape == v.labels.shape
        seen |= set(np.unique(v.labels).tolist()) - {0}
        assert (v.depth > 0).mean() > 0.3
    assert seen <= ids and 4 in seen and seen & props
    assert props <= {r.supported for r in seq.annotations.support}  # every prop rests on something
    assert set(seq.annotations.must_remove) == props
    state = _state(path)
    assert (path / "simulation.xml").is_file() and len(state["qpos"]) == 7 * len(props)
    assert set(state["moved"]) == {str(p) for p in props}
    assert state["domain"]["aspects"] == aspects


# ---------------------------------------------------------------- names and protocol

def test_domain_names_and_protocol() -> None:
    assert set(DOMAINS) == {"base", "printed", "geometry", "sparse", "stereo", "mixed", "scanned"}
    assert parse_domains(None) == ("base",) and parse_domains(["printed,sparse", "sparse"]) == ("printed", "sparse")
    assert parse_domains("base,stereo") == ("stereo",)
    with pytest.raises(SupportMapError, match="unknown domain"):
        parse_domains("glossy")
    assert resolve_domain(None, 3).is_base
    mixed = [tuple(resolve_domain("mixed", s).aspects) for s in range(40)]
    assert all(mixed) and len(set(mixed)) >= 6  # non-empty, and different combinations per scene
    assert mixed == [tuple(resolve_domain("mixed", s).aspects) for s in range(40)]  # deterministic
    split = leave_one_domain_out("printed")
    assert [d for d, _ in split["tune"]] == ["geometry", "sparse", "stereo"] and split["report"][0][0] == "printed"
    seeds = [s for d, s in split["tune"] + split["report"]]
    assert len(set(seeds)) == 4 and all(5000 <= s < 7000 for s in seeds)
    assert leave_one_domain_out("mixed")["report"][0][0] == "mixed"


# ---------------------------------------------------------------- appearance

def _hue_count(color: np.ndarray, mask: np.ndarray, share: float = 0.05) -> int:
    """Hue bins (12 of 30 degrees) holding at least ``share`` of the object's saturated pixels."""
    hsv = cv2.cvtColor(color, cv2.COLOR_RGB2HSV_FULL)[mask].astype(np.float32)
    ok = (hsv[:, 1] > 0.35 * 255) & (hsv[:, 2] > 0.15 * 255)
    if ok.sum() < 50:
        return 0
    hist = np.bincount((hsv[ok, 0] * 12 / 256).astype(int), minlength=12)
    return int((hist >= share * ok.sum()).sum())


def _hues_per_prop(path: Path, ids: list[int]) -> dict[int, int]:
    best: dict[int, int] = {}
    for v in read_sequence(path).views:
        for i in ids:
            mask = v.labels == i
            if mask.sum() >= 300:
                best[i] = max(best.get(i, 0), _hue_count(v.color, mask))
    return best


def test_printed_props_have_several_hues(tmp_path: Path) -> None:
    printed = generate_sequence(tmp_path / "printed", seed=4, n_views=3, domain="printed", templates=1, size=SMALL)
    _check_valid(printed, ["printed"])
    base = generate_sequence(tmp_path / "base", seed=4, n_views=3, templates=0, size=SMALL)
    dom = _state(printed)["domain"]
    styles = {int(k): v for k, v in dom["styles"].items()}
    assert set(styles.values()) >= {"printed", "grey"} and len(set(styles.values())) >= 3
    assert set(dom["lighting"]) == {"direction", "ambient", "key", "head", "shadows"}
    multi = [i for i, s in styles.items() if s in ("printed", "glossy_printed")]
    ours, theirs = _hues_per_prop(printed, multi), _hues_per_prop(base, multi)
    assert len(ours) >= 4
    # measured (seed 4): printed 3-8 hue bins per prop, the same props in the base domain 1-4
    assert min(ours.values()) >= 3 and np.median(list(ours.values())) >= 5
    assert np.median([theirs[i] for i in ours if i in theirs]) <= 2
    seq = read_sequence(printed)
    for i, s in styles.items():  # grey props are grey in the colour images
        if s == "grey":
            px = np.concatenate([v.color[v.labels == i] for v in seq.views]).astype(float)
            if len(px) > 100:
                assert np.median(px.max(axis=1) - px.min(axis=1)) < 20
    assert any((printed / "templates").iterdir())


# ---------------------------------------------------------------- geometry

def test_geometry_puts_flat_items_on_other_objects(tmp_path: Path) -> None:
    for seed in (1, 2):
        path = generate_sequence(tmp_path / f"g{seed}", seed=seed, n_views=2, domain="geometry", templates=0,
                                 size=SMALL)
        _check_valid(path, ["geometry"])
        scene = json.loads((path / "scene.json").read_text())
        kind = {o["id"]: o["name"].split(" ")[-1] for o in scene["objects"]}
        props = {o["id"] for o in scene["objects"] if o["class"] == "prop"}
        flat_on = [(a, b) for a, b, t in scene["support"] if kind[a] in FLAT and b in props and t == 1]
        assert flat_on, scene["support"]  # measured: 4 and 5 flat items on a prop (seeds 1, 2)
        assert scene["arrangements"][0] == "flat_pile"
        target, order = max(scene["must_remove"].items(), key=lambda kv: len(kv[1]))
        assert order and replay_order(path, int(target), order).damaged == []


def test_geometry_twins_share_size_and_colour() -> None:
    from supportmap.datasets.synthetic.layout import PropIds
    from supportmap.datasets.synthetic.piles import tight_stack, twins

    rng = np.random.default_rng(0)
    for make in (twins, tight_stack):
        bodies = make(PropIds(rng), rng, 0.0, 0.0, 0.72, 3)
        assert len({b.color for b in bodies}) == 1 and len({b.geoms[0].size for b in bodies}) == 1
    row = twins(PropIds(rng), rng, 0.0, 0.0, 0.72, 2)
    gap = np.linalg.norm(np.subtract(row[1].pos, row[0].pos)) - 2 * row[0].geoms[0].size[0]
    assert 0 < gap < 0.001  # touching


# ---------------------------------------------------------------- capture

def _headings(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heading (deg, about +z) and tilt below the horizontal (deg) of each camera's optical axis."""
    fwd = poses[:, :3, 2]
    return np.degrees(np.arctan2(fwd[:, 1], fwd[:, 0])), np.degrees(np.arcsin(-fwd[:, 2]))


def _gaps(heading: np.ndarray) -> np.ndarray:
    return np.abs((np.diff(heading) + 180.0) % 360.0 - 180.0)


def test_sparse_capture_from_poses_txt(tmp_path: Path) -> None:
    path = generate_sequence(tmp_path / "sparse", seed=1, n_views=8, domain="sparse", templates=0, size=SMALL)
    _check_valid(path, ["sparse"])
    rows = np.loadtxt(path / "poses.txt", ndmin=2)
    seq = read_sequence(path)
    assert 3 <= len(seq) <= 8 and rows.shape == (len(seq), 8)
    poses = np.stack([v.pose for v in seq.views])
    heading, tilt = _headings(poses)
    assert np.all((_gaps(heading) >= 30) & (_gaps(heading) <= 120)), _gaps(heading)
    assert np.all((tilt >= 20) & (tilt <= 60)), tilt
    assert np.ptp(poses[:, 2, 3]) > 0.1  # views at different heights
    info = _state(path)["domain"]["capture"]
    assert info["views"] == len(seq) and json.loads((path / "camera.json").read_text())["circular"] == info["circular"]


def test_sparse_poses_over_many_scenes() -> None:
    counts = set()
    for seed in range(300):
        poses, info = sparse_poses(np.array([0.0, 0.0, 0.8]), 8, np.random.default_rng([seed, 7919, 2]))
        heading, tilt = _headings(np.stack(poses))
        gaps = _gaps(heading)
        assert np.all((gaps >= 30) & (gaps <= 120)), (seed, gaps)
        assert np.all((tilt >= 20) & (tilt <= 60)), (seed, tilt)
        assert sum(info["gaps_deg"]) <= 330.01
        counts.add(len(poses))
    assert counts == set(range(3, 9))
    assert len(sparse_poses(np.zeros(3), 4, np.random.default_rng(0))[0]) <= 4


# ---------------------------------------------------------------- sensor

def _depth_stats(path: Path) -> dict[str, float]:
    """Table-top residuals (MAD) near 1 m and 1.5 m, readings on known surfaces, fattened table pixels."""
    seq = read_sequence(path)
    top = _state(path)["layout"]["table_top"]
    res, valid, fat = [], [], []
    for v in seq.views:
        table = v.labels == 4
        pts = v.points(table & (v.depth > 0), world=True)
        fat.append(float((pts[:, 2] > top + 0.015).sum()) / max(1, int(table.sum())))
        pts = pts[np.abs(pts[:, 2] - top) < 0.05]
        res.append(np.column_stack([np.linalg.norm(pts - v.pose[:3, 3], axis=1), pts[:, 2] - top]))
        valid.append(float((v.depth[v.labels > 0] > 0).mean()))
    r = np.concatenate(res)

    def mad(lo: float, hi: float) -> float:
        x = r[(r[:, 0] > lo) & (r[:, 0] < hi), 1]
        return float(1.4826 * np.median(np.abs(x - np.median(x))))

    return {"sigma_1m": mad(0.9, 1.1), "sigma_1_5m": mad(1.4, 1.7), "valid": float(np.mean(valid)),
            "fattened": float(np.mean(fat))}


def test_stereo_depth_differs_from_kinect(tmp_path: Path) -> None:
    kinect = generate_sequence(tmp_path / "kinect", seed=1, n_views=2, templates=0)
    stereo = generate_sequence(tmp_path / "stereo", seed=1, n_views=2, domain="stereo", templates=0)
    _check_valid(stereo, ["stereo"])
    cam = json.loads((stereo / "camera.json").read_text())
    assert (cam["width"], cam["height"], cam["fx"]) == (848, 480, 425.0)
    k, s = _depth_stats(kinect), _depth_stats(stereo)
    # measured (seed 1): Kinect 1.6 / 2.0 mm, stereo 4.1 / 8.3 mm; valid 0.93 / 0.84; fattened 0.001 / 0.01
    assert s["sigma_1m"] > 1.8 * k["sigma_1m"] and s["sigma_1_5m"] > 3 * k["sigma_1_5m"]
    assert s["sigma_1_5m"] / s["sigma_1m"] > 1.6  # grows with depth squared ((1.55 / 1.0)^2 = 2.4)
    assert s["valid"] < k["valid"] - 0.04
    assert s["fattened"] > 3 * k["fattened"] + 0.002


def test_stereo_noise_model() -> None:
    from supportmap.datasets.synthetic.noise import stereo_noise

    rng = np.random.default_rng(0)
    shape = (60, 200)
    textured = np.random.default_rng(1).uniform(0.2, 0.8, shape + (3,)).astype(np.float32)
    facing = np.full(shape, 0.95, np.float32)
    no_spec = np.zeros(shape, bool)
    err = {}
    for z in (1.0, 2.0):
        noisy = stereo_noise(np.full(shape, z, np.float32), facing, textured, no_spec, rng, None, 425.0)
        band = int(np.ceil(425.0 * 0.05 / z))
        assert not noisy[:, :band - 1].any() and (noisy[:, band + 1:] > 0).mean() > 0.99  # left band, then readings
        e = noisy[:, band + 1:] - z
        err[z] = float(1.4826 * np.median(np.abs(e - np.median(e))))  # robust: mismatches are 0.2% outliers
    assert err[2.0] / err[1.0] == pytest.approx(4.0, rel=0.25)  # sigma_z = z^2 0.08 / (f b)
    assert err[1.0] == pytest.approx(0.08 / (425 * 0.05) / 0.95, rel=0.3)
    flat = np.full(shape + (3,), 0.5, np.float32)
    holes = stereo_noise(np.full(shape, 1.0, np.float32), facing, flat, no_spec, rng, None, 425.0)
    assert 0.6 < float((holes[:, 30:] == 0).mean()) < 0.8  # no texture: most pixels unmatched
    step = np.zeros(shape, np.float32) + 1.5
    step[:, 100:] = 0.8  # a near surface on the right: its depth spreads 3 px over the far one
    fat = stereo_noise(step, facing, textured, no_spec, rng, None, 425.0)
    assert np.all(np.abs(fat[:, 97:100] - 0.8) < 0.05) and np.all(np.abs(fat[:, 90:95] - 1.5) < 0.2)


# ---------------------------------------------------------------- mixed, determinism, CLI

def test_mixed_dataset_is_deterministic_and_recorded(tmp_path: Path) -> None:
    # dataset seed 7: scene 0 draws printed + sparse + stereo, scene 1 printed + geometry
    paths = generate_dataset(tmp_path / "ds", 2, 2, seed=7, workers=1, domain="mixed", size=(160, 120),
                             templates=0)
    drawn = set()
    for i, path in enumerate(paths):
        expected = resolve_domain("mixed", scene_seed(7, i)).aspects
        _check_valid(path, expected)
        assert _state(path)["domain"]["names"] == ["mixed"]
        drawn |= set(expected)
        again = generate_sequence(tmp_path / f"again{i}", seed=scene_seed(7, i), n_views=2, domain="mixed",
                                  size=(160, 120), templates=0)
        files = sorted(p.relative_to(path) for p in path.rglob("*") if p.is_file())
        assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
        for f in files:
            assert (path / f).read_bytes() == (again / f).read_bytes(), f
    assert drawn == {"printed", "geometry", "sparse", "stereo"}


def test_synth_cli_domain_and_size(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["--quiet", "synth", "--out", str(tmp_path / "ds"), "--views", "3", "--workers", "1",
                              "--domain", "printed,sparse", "--size", "160x120", "--templates", "0"])
    assert res.exit_code == 0, res.output
    scene = tmp_path / "ds" / "scene_000"
    assert _state(scene)["domain"]["aspects"] == ["printed", "sparse"]
    assert read_sequence(scene).intrinsics.width == 160 and not (scene / "templates").exists()
    res = runner.invoke(app, ["--quiet", "synth", "--out", str(tmp_path / "bad"), "--domain", "shiny"])
    assert isinstance(res.exception, SupportMapError) and "unknown domain" in str(res.exception)
    assert not (tmp_path / "bad").exists()
    base = json.loads((tmp_path / "ds" / "scene_000" / "camera.json").read_text())
    assert base["height"] == 120


# ---------------------------------------------------------------- scanned meshes

def _scanned_kinds(path: Path) -> dict[int, str]:
    return {int(k): v for k, v in _state(path)["domain"]["scanned"]["props"].items()}


def _settled_vertices(path: Path) -> dict[int, tuple[np.ndarray, float]]:
    """World vertices of every scanned prop's mesh at its settled pose (from simulation.json), and the
    cosine between the mesh's up axis and the world's (1 = upright)."""
    from supportmap.datasets.synthetic.bodies import layout_from_dict, quat_to_rot
    from supportmap.datasets.synthetic.scanned import geom_vertices

    state = _state(path)
    layout = layout_from_dict(state["layout"])
    qpos = np.asarray(state["qpos"])
    out = {}
    for k, b in enumerate(sorted(layout.props, key=lambda b: b.id)):
        if b.geoms[0].kind.startswith("mesh:"):
            pos, quat = qpos[7 * k:7 * k + 3], qpos[7 * k + 3:7 * k + 7]
            rot = quat_to_rot(quat)
            out[b.id] = (geom_vertices(b.geoms[0]) @ rot.T + pos, float(rot[2, 2]))
    return out


@pytest.mark.parametrize("seed", [2, 3])
def test_scanned_props_have_their_mesh_size_and_physics_truth(tmp_path: Path, seed: int) -> None:
    from supportmap.datasets.synthetic.physics import free_poses, run, set_state
    from supportmap.datasets.synthetic.replay import load_simulation
    from supportmap.datasets.synthetic.scanned import KINDS

    path = generate_sequence(tmp_path / "s", seed=seed, n_views=4, domain="scanned", templates=0, size=SMALL)
    _check_valid(path, ["scanned"])
    kinds = _scanned_kinds(path)
    scene = json.loads((path / "scene.json").read_text())
    names = {o["id"]: o["name"] for o in scene["objects"]}
    assert len(kinds) >= 4 and all(names[i] == f"scanned {k}" for i, k in kinds.items())
    assert scene["arrangements"][0] == "scanned_on_box"
    seq = read_sequence(path)
    settled = _settled_vertices(path)
    verts = {i: v for i, (v, _) in settled.items()}
    top = _state(path)["layout"]["table_top"]
    on_table = {a for a, b, t in scene["support"] if b == 4}
    measured = 0
    for i, kind in kinds.items():
        pts = np.concatenate([v.points((v.labels == i) & (v.depth > 0), world=True) for v in seq.views])
        assert len(pts) >= 30, (i, kind)  # every scanned prop is in the depth and label images
        want_top = float(verts[i][:, 2].max())
        assert abs(float(np.percentile(pts[:, 2], 99)) - want_top) < 0.012, (i, kind)
        # nothing of the prop's pixels lies outside its mesh (the mesh is what was rendered)
        lo, hi = verts[i].min(axis=0) - 0.012, verts[i].max(axis=0) + 0.012
        assert np.mean(np.all((pts >= lo) & (pts <= hi), axis=1)) > 0.97, (i, kind)
        spec = KINDS[kind]
        upright = settled[i][1] > 0.97
        if spec.axis == 2 and upright and i in on_table and float(verts[i][:, 2].min()) < top + 0.005:
            # upright on the table: the measured height is a plausible size of the kind (bottle 18-25 cm ...)
            height = float(np.percentile(pts[:, 2], 99)) - top
            assert spec.size[0] - 0.012 < height < spec.size[1] + 0.012, (i, kind, height)
            measured += 1
        if kind == "can":  # the soda can's red print, through the OBJ's UV map
            rgb = np.concatenate([v.color[v.labels == i] for v in seq.views]).astype(int)
            assert np.mean((rgb[:, 0] > rgb[:, 1] + 30) & (rgb[:, 0] > rgb[:, 2] + 30)) > 0.5
    assert measured >= 1
    # settled scenes stay at rest
    sim, qpos = load_simulation(path)
    set_state(sim, qpos)
    before = free_poses(sim)
    run(sim, 1.0)
    after = free_poses(sim)
    assert max(float(np.linalg.norm(after[i][0] - before[i][0])) for i in before) < 0.003
    # the scanned item on the box: supported by it from below, must leave first, and falls if it does not
    box = next(b for a, b, t in scene["support"] if a in kinds and t == 1 and names.get(b, "").endswith(" box"))
    item = next(a for a, b, t in scene["support"] if b == box and a in kinds)
    assert item in scene["must_remove"][str(box)]
    assert replay_order(path, box, scene["must_remove"][str(box)]).damaged == []
    assert item in replay_order(path, box, []).damaged
    if seed == 2:  # the book leaning against the cereal box is side support
        cereal = [i for i, k in kinds.items() if k == "cereal"]
        assert any(b in cereal and t == 2 and names[a].endswith(" book") for a, b, t in scene["support"])


def test_scanned_combines_and_keeps_mixed(tmp_path: Path) -> None:
    path = generate_sequence(tmp_path / "sp", seed=4, n_views=2, domain="scanned,printed", templates=1,
                             size=(160, 120))
    _check_valid(path, ["printed", "scanned"])
    dom = _state(path)["domain"]
    kinds = _scanned_kinds(path)
    assert kinds and all(dom["styles"][str(i)] == "scanned" for i in kinds)  # scanned props keep their texture
    assert set(dom["styles"].values()) - {"scanned"}  # the other props are styled
    assert all((path / "templates" / str(i)).is_dir() for i in kinds)
    assert not any(resolve_domain("mixed", s).scanned for s in range(200))
    assert (domain_seed("scanned", "tune"), domain_seed("scanned", "report")) == (5600, 6600)
    assert domain_seed("mixed", "report") == 6400 and domain_seed("base", "tune") == 5500


def test_scanned_without_robosuite_names_the_install(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from supportmap.datasets.synthetic import scanned

    monkeypatch.setattr(scanned.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(SupportMapError, match=r"pip install --no-deps 'robosuite==1\.5\.2'"):
        generate_sequence(tmp_path / "x", seed=0, n_views=1, domain="scanned", templates=0, size=(32, 32))
    res = CliRunner().invoke(app, ["--quiet", "synth", "--out", str(tmp_path / "ds"), "--domain", "scanned",
                                   "--workers", "2"])
    assert isinstance(res.exception, SupportMapError) and "robosuite" in str(res.exception)
    assert not (tmp_path / "x").exists() and not (tmp_path / "ds" / "scene_000").exists()
