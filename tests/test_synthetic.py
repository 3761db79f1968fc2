"""Synthetic generator: native format, physics ground truth on hand-built scenes, order replay, determinism."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.native import read_sequence
from supportmap.datasets.synthetic import generate_sequence, hand_built, replay_order
from supportmap.datasets.types import StructureClass

# [supported, supporter, type] expected on each hand-built scene (table 4 on floor 1 everywhere)
EXPECTED_SUPPORT = {
    "stack3": [[4, 1, 1], [10, 4, 1], [11, 10, 1], [12, 11, 1]],
    "plate_on_two_boxes": [[4, 1, 1], [10, 4, 1], [11, 4, 1], [12, 10, 1], [12, 11, 1]],
    "leaning_book": [[4, 1, 1], [10, 4, 1], [11, 4, 1], [11, 10, 2]],
    "basket_two_bottles": [[4, 1, 1], [10, 4, 1], [11, 10, 3], [12, 10, 3]],
    "isolated": [[4, 1, 1], [10, 4, 1]],
    "two_level": [[4, 1, 1], [10, 4, 1], [11, 4, 1], [12, 11, 1], [13, 10, 1], [13, 12, 1]],
}
EXPECTED_MUST_REMOVE = {
    "stack3": {"10": [12, 11], "11": [12], "12": []},
    "plate_on_two_boxes": {"10": [12], "11": [12], "12": []},
    "leaning_book": {"10": [11], "11": []},
    "basket_two_bottles": {"10": [], "11": [], "12": []},
    "isolated": {"10": []},
    "two_level": {"10": [13], "11": [13, 12], "12": [13], "13": []},
}


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> dict[str, Path]:
    """Every hand-built scene, one frontal view each."""
    root = tmp_path_factory.mktemp("hand_built")
    return {name: hand_built(name, root / name) for name in EXPECTED_SUPPORT}


def _scene(path: Path) -> dict:
    return json.loads((path / "scene.json").read_text())


def test_circular_scene_loads_and_agrees(circular_scene: Path) -> None:
    seq = read_sequence(circular_scene)
    assert len(seq) == 6 and seq.circular and seq.has_poses and seq.has_labels
    assert seq.intrinsics.width == 640 and seq.intrinsics.fx == 525.0
    ids = seq.annotations.ids
    props = {o.id for o in seq.annotations.objects if o.cls == StructureClass.PROP}
    assert 4 <= len(props) <= 14 and min(props) >= 10
    assert seq.annotations.object(1).cls == StructureClass.FLOOR and seq.annotations.object(4).name == "table"
    seen = set()
    for v in seq.views:
        seen |= set(np.unique(v.labels).tolist()) - {0}
        # floor pixels back-projected with the pose land on z = 0 (+z up), table-top pixels near the table height
        floor = v.points(v.labels == 1, world=True)
        assert floor.shape[0] > 1000 and abs(np.median(floor[:, 2])) < 0.01
    assert seen <= ids and {1, 4} <= seen
    assert set(seq.annotations.must_remove) == props
    assert seq.templates and set(seq.templates) <= props and all(len(f) >= 1 for f in seq.templates.values())
    assert any(r.supporter == 1 and r.supported == 4 for r in seq.annotations.support)
    supported = {r.supported for r in seq.annotations.support}
    assert props <= supported  # every prop rests on something
    assert all(seq.annotations.object(r.supported).cls != StructureClass.FLOOR for r in seq.annotations.support)


def test_labels_match_settled_object_positions(circular_scene: Path) -> None:
    seq = read_sequence(circular_scene)
    state = json.loads((circular_scene / "simulation.json").read_text())
    qpos = np.asarray(state["qpos"])
    free = [b for b in state["layout"]["bodies"] if b["free"]]
    view = seq.views[0]
    for k, b in enumerate(sorted(free, key=lambda b: b["id"])):
        mask = view.labels == b["id"]
        if mask.sum() < 300:
            continue
        centre = qpos[7 * k:7 * k + 3]
        pts = view.points(mask, world=True)
        size = max(max(g["size"]) for g in b["geoms"])
        # every surface point of the object lies within its bounding sphere (plus Kinect noise)
        assert np.percentile(np.linalg.norm(pts - centre, axis=1), 95) < 1.8 * size + 0.02


def test_frontal_scene(frontal_scene: Path) -> None:
    seq = read_sequence(frontal_scene)
    assert len(seq) == 1 and not seq.circular
    pose = seq.views[0].pose
    assert pose[2, 3] > 1.0 and pose[1, 3] < -0.5  # above the table, in front of it (-y)


@pytest.mark.parametrize("name", sorted(EXPECTED_SUPPORT))
def test_hand_built_ground_truth(built: dict[str, Path], name: str) -> None:
    scene = _scene(built[name])
    assert sorted(scene["support"]) == EXPECTED_SUPPORT[name]
    assert scene["must_remove"] == EXPECTED_MUST_REMOVE[name]
    read_sequence(built[name])  # files valid


def test_hand_built_precedence(built: dict[str, Path]) -> None:
    assert _scene(built["stack3"])["precedence"] == [[11, 10], [12, 11]]
    assert _scene(built["two_level"])["precedence"] == [[12, 11], [13, 10], [13, 12]]
    assert _scene(built["basket_two_bottles"])["precedence"] == []


def test_replay_correct_and_wrong_orders(built: dict[str, Path]) -> None:
    stack = built["stack3"]
    good = replay_order(stack, target=10, order=[12, 11])
    assert good.damaged == [] and good.displacement == {}
    bad = replay_order(stack, target=10, order=[])
    assert bad.damaged == [11, 12] and all(bad.displacement[i] > 0.05 for i in (11, 12))
    half = replay_order(stack, target=10, order=[12])
    assert half.damaged == [11]
    plank = replay_order(built["two_level"], target=11, order=[12])
    assert plank.damaged == [13]
    assert replay_order(built["two_level"], target=11, order=[13, 12]).damaged == []
    # contents leave with their container
    assert replay_order(built["basket_two_bottles"], target=10, order=[]).damaged == []
    assert replay_order(built["leaning_book"], target=10, order=[]).damaged == [11]


def test_replay_rejects_unknown_ids(built: dict[str, Path]) -> None:
    with pytest.raises(DataFormatError, match="not a movable object"):
        replay_order(built["isolated"], target=4, order=[])
    with pytest.raises(DataFormatError, match="simulation"):
        replay_order(built["isolated"].parent, target=10, order=[])


def test_must_remove_replays_without_damage(circular_scene: Path) -> None:
    scene = _scene(circular_scene)
    checked = 0
    for target, order in scene["must_remove"].items():
        if order:
            res = replay_order(circular_scene, int(target), order)
            assert res.damaged == [], (target, order, res)
            checked += 1
    assert checked >= 1


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    a = generate_sequence(tmp_path / "a", seed=11, n_views=1, n_props=4, templates=1)
    b = generate_sequence(tmp_path / "b", seed=11, n_views=1, n_props=4, templates=1)
    c = generate_sequence(tmp_path / "c", seed=12, n_views=1, n_props=4, templates=1)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / "color/000000.png").read_bytes() != (c / "color/000000.png").read_bytes()
    assert len([o for o in _scene(a)["objects"] if o["class"] == "prop"]) == 4


def test_kinect_noise_model() -> None:
    from supportmap.datasets.synthetic.noise import kinect_noise

    rng = np.random.default_rng(0)
    shape = (60, 80)
    grey = np.full(shape + (3,), 0.5, np.float32)
    facing = np.full(shape, 0.9, np.float32)
    no_spec = np.zeros(shape, bool)
    err, step = {}, {}
    for z in (1.0, 3.0):
        noisy = kinect_noise(np.full(shape, z, np.float32), facing, grey, no_spec, rng)
        assert (noisy > 0).all()  # flat, lit, in range: no dropouts
        err[z] = float(np.std(noisy - z))
        vals = np.unique(noisy)
        step[z] = float(np.median(np.diff(vals)))
    # disparity quantisation in 1/8 px: step = z^2 / (f b 8) with f = 580 px, b = 7.5 cm
    assert step[3.0] == pytest.approx(9.0 / (580 * 0.075 * 8), rel=0.1)
    assert step[1.0] == pytest.approx(1.0 / (580 * 0.075 * 8), rel=0.1)
    assert err[3.0] > 4 * err[1.0] and 0.001 < err[1.0] < 0.004
    assert not kinect_noise(np.full(shape, 5.0, np.float32), facing, grey, no_spec, rng).any()  # beyond range
    glossy = kinect_noise(np.full(shape, 1.0, np.float32), np.ones(shape, np.float32), grey, ~no_spec, rng)
    assert not glossy.any()  # specular surface seen head-on
    dark = kinect_noise(np.full(shape, 1.0, np.float32), facing, grey * 0.05, no_spec, rng)
    assert 0.3 < float((dark == 0).mean()) < 0.7


def test_forced_arrangements_give_their_support_cases(tmp_path: Path) -> None:
    path = generate_sequence(tmp_path / "forced", seed=4, n_views=1, templates=0, noise=False,
                             arrangements=["stack3", "leaning", "containment2", "two_level"])
    scene = _scene(path)
    props = {o["id"] for o in scene["objects"] if o["class"] == "prop"}
    assert len(props) == 3 + 2 + 3 + 4
    types = {t for a, b, t in scene["support"] if a in props and b in props}
    assert types == {1, 2, 3}
    assert sum(t == 3 for _, _, t in scene["support"]) == 2  # two objects in the basket
    supporters = {}
    for a, b, _ in scene["support"]:
        supporters.setdefault(a, set()).add(b)
    assert any(len(s & props) == 2 for s in supporters.values())  # the two-level plank
    assert max(len(v) for v in scene["must_remove"].values()) >= 2


def test_unknown_arrangement_is_an_error(tmp_path: Path) -> None:
    from supportmap.datasets.errors import SupportMapError

    with pytest.raises(SupportMapError, match="unknown arrangement"):
        generate_sequence(tmp_path / "x", seed=0, n_views=1, arrangements=["pyramid"])


def test_noise_free_render_is_exact(tmp_path: Path) -> None:
    path = hand_built("isolated", tmp_path / "iso", n_views=3, noise=False)
    seq = read_sequence(path)
    state = json.loads((path / "simulation.json").read_text())
    centre = np.asarray(state["qpos"][:3])
    half = np.asarray([b for b in state["layout"]["bodies"] if b["id"] == 10][0]["geoms"][0]["size"])
    for view in seq.views:
        pts = view.points(view.labels == 10, world=True) - centre
        assert pts.shape[0] > 500
        # the settled box is axis-aligned to well under a degree: its points fill its half extents
        assert np.all(np.abs(pts) <= half + 0.003)
        assert pts[:, 2].max() == pytest.approx(half[2], abs=0.003)
        top = view.points(view.labels == 4, world=True)
        assert np.median(top[top[:, 2] > 0.6, 2]) == pytest.approx(0.72, abs=0.002)  # table top height


def test_layout_places_40_props_on_the_large_table_and_leaves_small_scenes_as_they_were() -> None:
    from supportmap.datasets.synthetic.layout import BIG_TABLE_HALF, TABLE_HALF, random_layout

    # drawn before the large table existed: the same seeds still give the same scenes
    pinned = {2027: (["two_level", "occlusion", "stack2", "occlusion"], 10, 0.723153),
              2028: (["two_level", "stack3", "leaning", "single"], 10, 0.735553),
              2029: (["stack3", "two_level"], 7, 0.702305)}
    for seed, (arr, n, top) in pinned.items():
        lay = random_layout(np.random.default_rng([seed, 0]), None)
        assert lay.arrangements == arr and sum(b.free for b in lay.bodies) == n
        assert lay.table_top == pytest.approx(top, abs=1e-6)
        assert lay.body(4).geoms[0].size[:2] == TABLE_HALF
    for seed in range(4):
        lay = random_layout(np.random.default_rng([seed, 0]), 40)
        props = [b for b in lay.bodies if b.free]
        assert len(props) == 40 and len({b.id for b in props}) == 40
        assert lay.body(4).geoms[0].size[:2] == BIG_TABLE_HALF
        xy = np.array([b.pos[:2] for b in props])
        assert np.all(np.abs(xy) < np.array(BIG_TABLE_HALF))  # every prop starts over the table top
        again = random_layout(np.random.default_rng([seed, 0]), 40)
        assert [b.pos for b in again.bodies] == [b.pos for b in lay.bodies]  # deterministic
    assert sum(b.free for b in random_layout(np.random.default_rng([0, 0]), 24).bodies) == 24
