"""Faults in the files around a run: a damaged cache, undecodable names, oversized embedded images,
malformed scene.json and poses.txt, and evaluation data assembled from symbolic links.

Each test injects the fault into a small generated scene and checks the outcome: a DataFormatError
naming the file, or a run that goes on, says what it did and gets the same answer as a clean one.
"""

from __future__ import annotations

import base64
import copy
import json
import logging
import os
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from supportmap.config import load_config
from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.native import parse_scene, read_poses, read_scene, read_sequence
from supportmap.pipeline import run_pipeline
from supportmap.stages import Cache, code_digest


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A generated scene of three views (labels, poses, scene.json, simulation files)."""
    from supportmap.datasets.synthetic import generate_sequence

    return generate_sequence(tmp_path_factory.mktemp("faults-files") / "scene", seed=5, n_views=3, templates=0)


def _config(report: bool = False):
    return load_config(segmentation={"regions": "labels"}, pipeline={"use_given_poses": True},
                       output={"map": False, "overlays": report, "report": report})


def _copy_scene(src: Path, dst: Path, simulation: bool = True) -> Path:
    ignore = shutil.ignore_patterns("templates") if simulation else shutil.ignore_patterns("templates", "simulation.*")
    shutil.copytree(src, dst, ignore=ignore)
    return dst


# ---------------------------------------------------------------- the stage cache

def _without(data: dict, key: str) -> dict:
    """``data`` with ``key`` taken out wherever it is nested in dicts."""
    return {k: _without(v, key) if isinstance(v, dict) else v for k, v in data.items() if k != key}


def test_corrupt_cache_entries_are_recomputed(scene, tmp_path, caplog):
    seq = read_sequence(scene)
    cfg = _config()
    fresh_dir, cache = tmp_path / "fresh", tmp_path / ".out.cache"
    fresh = run_pipeline(seq, cfg, cache_dir=fresh_dir, resume=True)
    shutil.copytree(fresh_dir, cache)
    npz = sorted(cache.glob("view-*.npz"))
    assert len(npz) == 3
    truncated = npz[0]
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    incomplete = npz[1].with_suffix(".json")           # a key taken out: it was KeyError: 'relations'
    incomplete.write_text(json.dumps(_without(json.loads(incomplete.read_text()), "relations")))

    with caplog.at_level(logging.WARNING, logger="supportmap.pipeline"):
        again = run_pipeline(seq, cfg, cache_dir=cache, resume=True)
    assert again.cache == {"hits": 1, "misses": 2}
    assert again.support == fresh.support and again.orders == fresh.orders
    assert all(np.array_equal(a, b) for a, b in zip(again.regions, fresh.regions))
    warned = "\n".join(r.getMessage() for r in caplog.records)
    assert str(truncated) in warned and str(incomplete) in warned

    # the broken entries were replaced by entries equal in content to fresh ones, and now hit
    for f in npz:
        got, want = Cache(cache).load(f.stem), Cache(fresh_dir).load(f.stem)
        assert got is not None and got[1] == want[1]
        assert got[0].keys() == want[0].keys() and all(np.array_equal(got[0][k], want[0][k]) for k in got[0])
    assert run_pipeline(seq, cfg, cache_dir=cache, resume=True).cache == {"hits": 3, "misses": 0}


def test_cache_entry_checks(tmp_path):
    labels = np.arange(12, dtype=np.uint16).reshape(3, 4)
    info = {"classes": {"1": "prop"}, "relations": [{"supported": 2, "supporter": 1, "type": "below"}]}
    c = Cache(tmp_path)
    c.store("k", {"labels": labels}, info)
    assert c.load("k", arrays=("labels",), keys=("classes", "relations"))[1] == info

    def broken(problem: str, path: Path, **required) -> None:
        cache = Cache(tmp_path)
        assert cache.load("k", **required) is None and cache.misses == 1
        assert len(cache.warnings) == 1 and str(path) in cache.warnings[0] and problem in cache.warnings[0]
        Cache(tmp_path).store("k", {"labels": labels}, info)   # repaired for the next case

    js, npz = tmp_path / "k.json", tmp_path / "k.npz"
    entry = json.loads(js.read_text())
    entry["info"]["relations"][0]["type"] = "side"             # altered, still well-formed
    js.write_text(json.dumps(entry))
    broken("checksum", js)
    data = bytearray(npz.read_bytes())
    data[-40] ^= 0xFF                                          # one byte of the arrays flipped
    npz.write_bytes(bytes(data))
    broken("checksum", npz)
    js.write_bytes(b"\xff\xfe{")
    broken("not valid JSON", js)
    js.write_text(json.dumps(info))                            # an entry written before checksums
    broken("version", js)
    npz.unlink()
    broken("missing", npz)
    assert Cache(tmp_path).load("k", arrays=("poses",)) is None
    broken("no array 'poses'", js, arrays=("poses",))
    broken("no key 'pairs'", js, keys=("pairs",))
    assert not list(tmp_path.glob(".*"))                      # no temporary files left


# ---------------------------------------------------------------- names UTF-8 cannot encode

@pytest.mark.skipif(sys.platform != "linux", reason="file names of arbitrary bytes are a Linux case")
def test_undecodable_view_name_does_not_lose_the_run(scene, tmp_path):
    from supportmap.results import write_results

    root = _copy_scene(scene, tmp_path / "seq")
    bad = os.fsdecode(b"view\xff")                            # a file name that is not UTF-8 (Linux)
    for sub in ("color", "depth", "labels"):
        os.rename(root / sub / "000000.png", root / sub / f"{bad}.png")
    ann = json.loads((root / "scene.json").read_text())
    props = [o for o in ann["objects"] if o["class"] == "prop"]
    for o in props:
        o["name"] = o["name"] + "\udcfe"                        # lone surrogates in scene.json's names
    (root / "scene.json").write_text(json.dumps(ann))
    seq = read_sequence(root)
    assert bad in [v.name for v in seq.views]

    out = write_results(tmp_path / "out", run_pipeline(seq, _config(report=True)))
    report = (out / "report.html").read_bytes().decode("utf-8")
    assert "view\\xff" in report and "\\xfe" in report
    for name in ("support.json", "order.json", "timings.json"):
        data = json.loads((out / name).read_text(encoding="utf-8"))
        json.dumps(data, ensure_ascii=False).encode("utf-8")     # nothing left that UTF-8 cannot encode
    meta = json.loads((out / "timings.json").read_text())
    assert "view\\xff" in meta["views"]
    assert any(n.endswith("\\xfe") for n in meta["names"].values())
    assert len(list((out / "overlays").glob("*.png"))) == len(seq)


# ---------------------------------------------------------------- LabelMe embedded images

def _fake_png(w: int, h: int) -> bytes:
    """A PNG header claiming w x h (nothing decodable behind it: the size must be refused first)."""
    ihdr = b"IHDR" + w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + (13).to_bytes(4, "big") + ihdr + b"\0" * 4 + b"\0\0\0\0IEND\xaeB`\x82"


def _fake_jpeg(w: int, h: int) -> bytes:
    """A JPEG with an APP0 segment and a baseline frame header claiming w x h."""
    app0 = b"\xff\xe0" + (16).to_bytes(2, "big") + b"JFIF\0\1\1\0\0\1\0\1\0\0"
    sof = b"\xff\xc0" + (11).to_bytes(2, "big") + b"\x08" + h.to_bytes(2, "big") + w.to_bytes(2, "big") + b"\1\1\x11\0"
    return b"\xff\xd8" + app0 + sof + b"\xff\xd9"


@pytest.mark.parametrize("image, size", [(_fake_png(20000, 20000), "20000x20000"),
                                         (_fake_jpeg(30000, 600), "30000x600")], ids=["png", "jpeg"])
def test_labelme_embedded_image_size_checked_before_decoding(tmp_path, image, size):
    from supportmap.datasets.loaders.labelme import load_labelme
    from supportmap.datasets.native import write_png

    doc = {"version": "5.2.1", "shapes": [{"label": "cup_1", "points": [[1, 1], [5, 1], [5, 5]]}],
           "imagePath": "gone.png", "imageData": base64.b64encode(image).decode("ascii"),
           "imageHeight": 48, "imageWidth": 64}
    (tmp_path / "a.json").write_text(json.dumps(doc))
    (tmp_path / "depth").mkdir()
    write_png(tmp_path / "depth" / "a.png", np.ones((48, 64), np.uint16))
    with pytest.raises(DataFormatError) as info:
        load_labelme(tmp_path)
    assert info.value.path == tmp_path / "a.json" and size in str(info.value) and "limit" in str(info.value)


def test_labelme_sizes_refused_or_read(tmp_path):
    from supportmap.datasets.loaders.labelme import image_size, load_labelme, read_labelme_json

    ok, png = cv2.imencode(".png", np.zeros((48, 64, 3), np.uint8))
    ok, jpg = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert image_size(png.tobytes()) == (64, 48) and image_size(jpg.tobytes()) == (64, 48)
    assert image_size(b"BM" + b"\0" * 40) is None and image_size(b"\xff\xd8\xff") is None
    doc = {"shapes": [], "imageHeight": 48, "imageWidth": 20000}
    (tmp_path / "big.json").write_text(json.dumps(doc))
    with pytest.raises(DataFormatError, match="imageWidth 20000 is absurd"):
        read_labelme_json(tmp_path / "big.json")
    # a real embedded image still loads
    (tmp_path / "big.json").unlink()
    doc = {"shapes": [{"label": "cup_1", "points": [[1, 1], [30, 1], [30, 30]]}], "imageHeight": 48,
           "imageWidth": 64, "imageData": base64.b64encode(png.tobytes()).decode("ascii")}
    (tmp_path / "a.json").write_text(json.dumps(doc))
    (tmp_path / "depth").mkdir()
    cv2.imwrite(str(tmp_path / "depth" / "a.png"), np.ones((48, 64), np.uint16))
    seq = load_labelme(tmp_path)
    assert seq.views[0].color.shape == (48, 64, 3) and seq.views[0].labels.max() == 1


# ---------------------------------------------------------------- scene.json and poses.txt

BASE_SCENE = {"objects": [{"id": 1, "name": "floor", "class": "floor"}, {"id": 4, "name": "table", "class": "furniture"},
                          {"id": 10, "name": "box", "class": "prop"}],
              "support": [[10, 4, 1], [4, 1, "below"]], "must_remove": {"4": [10]}, "precedence": [[10, 4]]}


@pytest.mark.parametrize("field, value, problem", [
    ("support", [[None, 4, 1]], "support[0]: None is not an object id"),
    ("support", [[10, 4, [1]]], "support[0] has an unknown type [1]"),
    ("support", [[10, 4]], "support[0] must be [supported, supporter, type]"),
    ("support", [[10, 4, True]], "support[0] has an unknown type True"),
    ("support", [[10, 4, float("nan")]], "support[0] has an unknown type nan"),
    ("support", [[10.0, 4, 1]], "support[0]: 10.0 is not an object id"),
    ("support", {"10": 4}, "'support' must be a list"),
    ("objects", 5, "'objects' must be a list"),
    ("objects", [7], "objects[0] must be an object"),
    ("objects", [{"id": True}], "objects[0]: True is not an object id"),
    ("objects", [{"id": "3"}], "objects[0]: '3' is not an object id"),
    ("objects", [{"id": 2 ** 40}], "ids must be positive integers"),
    ("objects", [{"id": 3, "class": ["prop"]}], "objects[0]: class ['prop'] is not one of"),
    ("objects", [{"id": 3, "name": None}], "objects[0]: name must be a string"),
    ("objects", [{"name": "box"}], "objects[0] has no 'id'"),
    ("must_remove", {"x": [10]}, "must_remove: key 'x' is not an object id"),
    ("must_remove", {"4": 10}, "must_remove[4] must be a list of ids"),
    ("precedence", [[10, [4]]], "precedence[0]: [4] is not an object id"),
    ("precedence", 3, "'precedence' must be a list"),
])
def test_malformed_scene_json_names_the_file(tmp_path, field, value, problem):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({**BASE_SCENE, field: value}))
    with pytest.raises(DataFormatError) as info:
        read_scene(path)
    msg = str(info.value)
    assert info.value.path == path and problem in msg and "\n" not in msg, msg


WEIRD = [None, True, False, 0, -1, 1.5, 4.0, float("nan"), float("inf"), "x", "4", "", [], [1], [[1]], {}, {"a": 1},
         2 ** 70, "below", 3, [None], "\udcff"]


def _places(obj, at=()):
    """Every position in a JSON-like value, as a key path."""
    yield at
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        yield from _places(v, at + (k,))


def test_parse_scene_fuzz_only_data_format_errors():
    """A wrong value at every position of a valid scene: either accepted as valid or a one-line DataFormatError."""
    path = Path("scene.json")
    parse_scene(path, BASE_SCENE)
    refused = 0
    for at in _places(BASE_SCENE):
        for value in WEIRD:
            data = copy.deepcopy(BASE_SCENE)
            if not at:
                data = value
            else:
                node = data
                for k in at[:-1]:
                    node = node[k]
                node[at[-1]] = value
            try:
                ann = parse_scene(path, data)
            except DataFormatError as exc:
                assert exc.path == path and "\n" not in str(exc)
                refused += 1
                continue
            assert all(isinstance(o.id, int) and o.id > 0 for o in ann.objects)   # what passes is well-typed
            assert all(r.supported in ann.ids and r.supporter in ann.ids for r in ann.support)
    assert refused > 300


def test_scene_json_nested_too_deeply(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text('{"objects": ' + "[" * (sys.getrecursionlimit() * 2) + "]" * (sys.getrecursionlimit() * 2) + "}")
    with pytest.raises(DataFormatError) as info:
        read_scene(path)
    assert info.value.path == path


def test_poses_not_utf8_names_the_file(scene, tmp_path):
    root = _copy_scene(scene, tmp_path / "seq")
    lines = (root / "poses.txt").read_bytes().splitlines(keepends=True)
    lines[1] = b"1 0.1 0.2 0.3 0 0 0 1 \xe9t\xe9\n"
    (root / "poses.txt").write_bytes(b"".join(lines))
    with pytest.raises(DataFormatError) as info:
        read_sequence(root)
    assert info.value.path == root / "poses.txt" and "line 2: not UTF-8" in str(info.value)
    (root / "poses.txt").write_bytes(b"0 nan 0 0 0 0 0 1\n")
    with pytest.raises(DataFormatError, match="line 1: translation is not finite"):
        read_poses(root / "poses.txt")


# ---------------------------------------------------------------- evaluation data

def test_eval_follows_symlinked_scenes(scene, tmp_path):
    from supportmap.evaluation.batch import find_sequences

    store, data = tmp_path / "store", tmp_path / "data"
    for name in ("a", "b"):
        _copy_scene(scene, store / name)
    (data / "set").mkdir(parents=True)
    os.symlink(store / "a", data / "scene_a")
    os.symlink(store / "b", data / "set" / "scene_b")
    os.symlink(store / "a", data / "set" / "again_a")          # a second link to one scene counts once
    os.symlink(data, data / "set" / "loop")                     # a link loop ends
    found = find_sequences(data)
    assert found == [data / "scene_a", data / "set" / "scene_b"]


def test_eval_physics_not_available_without_simulation_files(scene, tmp_path):
    from supportmap.evaluation.batch import run_batch
    from supportmap.evaluation.tables import markdown_report

    _copy_scene(scene, tmp_path / "data" / "real", simulation=False)
    out = run_batch(tmp_path / "data", {"regions": "labels", "given_poses": True, "physics": True,
                                        "detection": False}, workers=1)
    r = out["scenes"][0]
    assert r["ok"] and r["physics"]["available"] is False and "not available" in r["physics"]["reason"]
    assert "physics" not in out["summary"] and out["summary"]["physics_unavailable"] == ["real"]
    text = markdown_report([out])
    assert "physics replay | n/a for 1 scene without simulation files" in text and "0.0 (0/" not in text


def test_a_cache_entry_written_by_other_code_is_a_quiet_miss(tmp_path):
    """An entry's key holds its inputs and settings, not the code: an entry written by another version of
    supportmap (its code digest differs) is recomputed, without a warning, and the fresh one is used."""
    labels = np.arange(12, dtype=np.uint16).reshape(3, 4)
    Cache(tmp_path).store("k", {"labels": labels}, {"n": 1})
    js = tmp_path / "k.json"
    entry = json.loads(js.read_text())
    assert entry["code"] == code_digest() and len(entry["code"]) == 16
    entry["code"] = "0" * 16                                   # written by other code
    js.write_text(json.dumps(entry))
    cache = Cache(tmp_path)
    assert cache.load("k", arrays=("labels",)) is None
    assert (cache.misses, cache.stale, cache.warnings) == (1, 1, [])
    assert list(cache.entries("k")) == []                      # nor offered to an incremental run
    cache.store("k", {"labels": labels}, {"n": 1})
    got = Cache(tmp_path).load("k", arrays=("labels",))
    assert got is not None and np.array_equal(got[0]["labels"], labels)
