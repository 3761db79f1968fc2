"""report.html and overlays: self-contained, escaped, and drawing what they claim."""

from __future__ import annotations

import base64
import re

import cv2
import numpy as np

from supportmap.overlays import PANEL_WIDTH, TYPE_COLORS, draw_overlay, region_centroids
from supportmap.report import build_report, support_graph_svg
from test_results import small_results

EVIL = '<script>alert("x")</script>'


def test_report_escapes_input_strings():
    res = small_results()
    res.names = {1: EVIL, 3: "table & <b>chair</b>"}
    res.view_names = ["<img src=x onerror=alert(1)>", "v1"]
    res.warnings = [f"view {EVIL} overlaps nothing"]
    res.registration = [{"i": 0, "j": 1, "fitness": 0.91, "reason": EVIL}]
    page = build_report(res, title=EVIL)
    assert "<script" not in page.lower()
    assert "<img src=x" not in page and "<b>chair" not in page
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;" in page
    assert "table &amp; &lt;b&gt;chair&lt;/b&gt;" in page


def test_report_is_self_contained_and_complete():
    res = small_results()
    res.overlays = [np.full((60, 800, 3), 120, np.uint8), np.zeros((60, 800, 3), np.uint8)]
    res.registration = [{"i": 0, "j": 1, "fitness": 0.91, "rmse": 0.004}]
    page = build_report(res)
    assert "http://" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "")
    imgs = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
    assert len(imgs) == 2
    img = cv2.imdecode(np.frombuffer(base64.b64decode(imgs[0]), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[1] == 480                              # downscaled
    assert "<svg" in page and page.count("<line ") == 1     # one fused relation drawn
    assert "0.91" in page and "registration" in page        # pair quality and stage times
    assert "T<sub>R</sub>" in page and "view,1,2,3" not in page
    assert "remove in order: 1" in page


def test_graph_arrow_goes_from_supporter_to_supported():
    regions = [{"id": 1, "class": "prop"}, {"id": 2, "class": "furniture"}]
    svg = support_graph_svg(regions, [{"supported": 1, "supporter": 2, "type": "side", "frequency": 3}], size=400)
    # the supporter (2) is drawn below what it supports (1): the arrow runs upwards
    m = re.search(r'<line x1="([\d.]+)" y1="([\d.]+)" x2="([\d.]+)" y2="([\d.]+)" stroke="(#\w+)"', svg)
    assert m is not None and float(m.group(2)) > float(m.group(4))
    assert m.group(5) == "#%02x%02x%02x" % TYPE_COLORS["side"]


def test_overlay_draws_arrow_numbers_and_hidden_panel():
    color = np.full((120, 160, 3), 90, np.uint8)
    reg = np.zeros((120, 160), np.int32)
    reg[10:50, 60:100] = 4      # supported, on top
    reg[70:110, 20:140] = 2     # supporter
    assert region_centroids(reg) == {2: (80, 90), 4: (80, 30)}
    rel = [{"supported": 4, "supporter": 2, "type": "below"}]
    steps = [{"region": 4, "visible": True}, {"region": 9, "visible": False}]
    img = draw_overlay(color, reg, rel, steps, target=2, names={9: "hidden mug"})
    assert img.shape == (120, 160 + PANEL_WIDTH, 3)
    mid = img[55:65, 75:86].reshape(-1, 3)           # between the two regions: the green arrow shaft
    assert (np.abs(mid.astype(int) - TYPE_COLORS["below"]).sum(axis=1) < 60).any()
    panel = img[:, 160:]
    assert (panel < 100).any()                        # text written in the panel
    def red(pic):
        return ((pic[:, 160:, 0] > 150) & (pic[:, 160:, 1] < 60)).any()

    assert red(draw_overlay(color, reg, rel, steps))             # the hidden list (red) is drawn
    assert not red(draw_overlay(color, reg, rel, steps[:1]))     # nothing hidden: no red list


def test_report_embeds_at_most_max_images():
    from supportmap.report import MAX_IMAGES

    res = small_results()
    res.overlays = [np.full((6, 8, 3), k, np.uint8) for k in range(MAX_IMAGES + 6)]
    res.view_names = [f"v{k}" for k in range(len(res.overlays))]
    page = build_report(res)
    assert page.count("data:image/png;base64,") == MAX_IMAGES
    assert f"({MAX_IMAGES} of {MAX_IMAGES + 6}; all in overlays/)" in page
    assert "alt='v0'" in page and f"alt='v{MAX_IMAGES + 5}'" in page    # first and last view kept


def test_threads_draw_and_encode_the_same_pictures():
    from supportmap.overlays import result_overlays

    rng = np.random.default_rng(3)
    colors = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(4)]
    regions = [np.kron(rng.integers(0, 4, (6, 8)), np.ones((8, 8), np.int64)).astype(np.uint16) for _ in range(4)]
    rels = [{"supported": 2, "supporter": 1, "type": "below"}, {"supported": 3, "supporter": 1, "type": "side"}]
    orders = [{"target": 3, "order": [2], "per_view": [{"view": v, "steps": [{"region": 2, "visible": v % 2 == 0}]}
                                                         for v in range(4)]}]
    one = result_overlays(colors, regions, rels, orders, [0, 1, 2, 3], {}, workers=1)
    two = result_overlays(colors, regions, rels, orders, [0, 1, 2, 3], {}, workers=2)
    assert len(one) == 4 and all((a == b).all() for a, b in zip(one, two))
    assert not (one[0] == one[1]).all()
    res = small_results()
    res.overlays = one[:2]
    assert build_report(res, workers=2) == build_report(res, workers=1)
