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
