"""T_R in one call (multiview/region_table.region_table) against the table the pipeline fuses."""

from __future__ import annotations

import functools

import numpy as np


def test_one_call_reproduces_the_pipelines_table(circular_scene, monkeypatch):
    from supportmap.config import load_config
    from supportmap.datasets.native import read_sequence
    from supportmap.multiview import region_table as rtm
    from supportmap.multiview import unmerge
    from supportmap.pipeline import run_pipeline

    seq = read_sequence(circular_scene)
    cfg = load_config(segmentation={"regions": "segment"}, output={"map": False, "overlays": False, "report": False})
    seen: dict[str, object] = {}

    def spy(name, fn):
        """``fn`` recording its arguments and result under ``name`` (the signature kept for the pipeline)."""
        @functools.wraps(fn)
        def call(*args, **kwargs):
            seen[name] = (args, kwargs)
            seen[name + " result"] = out = fn(*args, **kwargs)
            return out
        return call

    with monkeypatch.context() as m:
        m.setattr(rtm, "build_region_table", spy("build", rtm.build_region_table))
        m.setattr(unmerge, "split_mixed_regions", spy("mixed", unmerge.split_mixed_regions))
        m.setattr(unmerge, "split_stacked_regions", spy("stacked", unmerge.split_stacked_regions))
        res = run_pipeline(seq, cfg)
    (views, labels), mapping = seen["build"]
    (_, classes), _ = seen["mixed"]
    (_, relations, _), _ = seen["stacked"]
    assert "poses" in mapping and mapping["circular"] is True
    fused = seen["stacked result"]
    assert np.array_equal(res.table, fused.table)

    one = rtm.region_table(views, labels, classes, relations, split_mixed_min_views=cfg.fusion.split_mixed_min_views,
                           split_stacked_min_views=cfg.fusion.split_stacked_min_views, **mapping)
    assert np.array_equal(one.table, res.table) and one.aliases == fused.aliases and one.log == fused.log
    # the splits did change the table here (measured: 30 global regions built, 31 after the stacked split)
    built = rtm.build_region_table(views, labels, **mapping)
    assert one.n_global > built.n_global
    # and with both splits off the one call is the built table
    bare = rtm.region_table(views, labels, classes, relations, split_mixed_min_views=0, split_stacked_min_views=0,
                            **mapping)
    assert np.array_equal(bare.table, built.table) and bare.aliases == built.aliases


def test_memo_gives_the_same_table_on_a_grown_sequence(circular_scene):
    """A build over one more view reuses the earlier build's cues, pair matches and co-visible votes
    (in memory, and read back from a cache entry) and gives the table a build without the memo gives."""
    from supportmap.config import load_config
    from supportmap.datasets.native import read_sequence
    from supportmap.multiview import region_table as rtm
    from supportmap.stages import mapping_settings

    seq = read_sequence(circular_scene)
    kw = mapping_settings(load_config()).keywords
    views, labels = seq.views, [v.labels for v in seq.views]
    memo = rtm.MappingMemo()
    rtm.build_region_table(views[:-1], labels[:-1], circular=True, memo=memo, **kw)
    assert memo.hits == 0 and memo.items("match") and memo.items("covisible")
    fresh = rtm.build_region_table(views, labels, circular=True, **kw)
    grown = rtm.build_region_table(views, labels, circular=True, memo=memo, **kw)
    assert np.array_equal(grown.table, fresh.table) and grown.aliases == fresh.aliases and grown.log == fresh.log
    # 5 views' cues, pairs 0-1 .. 3-4 and the co-visible votes among views 0-4 came from the memo
    assert memo.hits >= 5 + 4 + 5 * 4
    # the same from a cache entry (run --resume in a new process): no cues kept, the pairs and votes read back
    arrays, info = rtm.memo_entry(memo, memo.last_keys)
    loaded = rtm.MappingMemo()
    assert rtm.memo_load(loaded, arrays, info) == len(info["match"]) + len(info["covisible"])
    again = rtm.build_region_table(views, labels, circular=True, memo=loaded, **kw)
    assert np.array_equal(again.table, fresh.table) and again.aliases == fresh.aliases and again.log == fresh.log
    # every pair of the 6-view circle (the 5-view circle's closing pair 4->0 is stored but not asked for) and
    # every ordered pair's votes
    assert loaded.hits == 6 + 6 * 5 and len(info["match"]) == 7
    # another pose for view 2 is another key: its pairs are computed again
    moved = [v.pose.copy() for v in views]
    moved[2][:3, 3] += 0.01
    before = loaded.misses
    rtm.build_region_table(views, labels, circular=True, memo=loaded, poses=moved, **kw)
    assert loaded.misses - before >= 1 + 2 + 2 * 5
