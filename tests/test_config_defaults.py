"""One default per setting: every config field that feeds a stage function's keyword has that keyword's default.

A field whose default differs from the function's makes the Python API (functions called with their
defaults) and the CLI (functions called with the config) give different answers. The table below names
every (config field, function, keyword); a field of a stage section missing from it fails the test too,
so a new field has to say where it goes.
"""

from __future__ import annotations

import inspect

import pytest

from supportmap.config import Config
from supportmap.incremental import resume_registration
from supportmap.inference.detection import detect_target
from supportmap.inference.regions import compute_regions
from supportmap.inference.rules import rules_support
from supportmap.inference.segmentation import segment_view
from supportmap.inference.support import infer_view_support
from supportmap.multiview.cross_view import CrossViewSettings
from supportmap.multiview.fusion import fuse_support
from supportmap.multiview.mapping import map_two_views
from supportmap.multiview.physics import check_support
from supportmap.multiview.region_table import build_region_table
from supportmap.multiview.unmerge import split_mixed_regions, split_stacked_regions
from supportmap.registration.tsdf import build_map
from supportmap.registration.sequence import register_sequence

CONFIG = Config()

# fields with no function keyword: choices of the pipeline itself, or read by a stage as a whole
NOT_KEYWORDS = {
    "segmentation.regions", "segmentation.merge", "segmentation.merge_model", "segmentation.cross_view",
    "inference.models",
    "inference.rules",  # its fields are rules_support's keywords, below
    "pipeline.use_given_poses", "pipeline.per_view_workers", "pipeline.prewarm",
    "output.overlays", "output.report", "output.map", "output.redwood_log", "verify.physics",
}

RENAMED = [  # (config field, function, keyword) where the names differ or one field feeds several functions
    ("registration.backend", register_sequence, "backend"),
    ("registration.map_voxel_size", build_map, "points_voxel_size"),
    ("output.mesh_voxel_size", build_map, "voxel_size"),
    ("output.mesh_trunc_voxels", build_map, "trunc_voxels"),
    ("output.mesh_max_depth", build_map, "depth_max"),
    ("output.mesh_weight_threshold", build_map, "weight_threshold"),
    ("segmentation.min_region_pixels", segment_view, "min_pixels"),
    ("fusion.partial_support_margin", fuse_support, "margin"),
    ("fusion.min_covisible_share", fuse_support, "min_share"),
    ("fusion.rival_keep_share", fuse_support, "keep_share"),
    ("fusion.side_share_factor", fuse_support, "side_factor"),
    ("fusion.min_covisible_views", fuse_support, "min_views"),
    ("fusion.split_mixed_min_views", split_mixed_regions, "min_views"),
    ("fusion.split_stacked_min_views", split_stacked_regions, "min_views"),
    ("output.map_stride", build_map, "points_stride"),
    ("output.map_points_from", build_map, "points_from"),
    ("output.map_max_depth", build_map, "points_max_depth"),
    ("output.map_max_points", build_map, "points_max_points"),
    ("mapping.ratio", map_two_views, "ratio"),                 # build_region_table passes them on (**params)
    ("mapping.inlier_threshold", map_two_views, "inlier_threshold"),
    ("mapping.behind", map_two_views, "behind"),
    ("inference.method", infer_view_support, "method"),
    ("inference.max_points", infer_view_support, "max_points"),
    ("segmentation.cross_view_cut", CrossViewSettings, "cut"),
    ("inference.boundary_px", infer_view_support, "boundary_px"),
    ("inference.band_px", infer_view_support, "band_px"),
    ("inference.baseline_tol", infer_view_support, "baseline_tol"),
    ("inference.region_min_pixels", infer_view_support, "region_min_pixels"),
    ("inference.boundary_px", compute_regions, "boundary_px"),   # infer_view_support passes them on
    ("inference.band_px", compute_regions, "band_px"),
    ("inference.baseline_tol", compute_regions, "baseline_tol"),
    ("inference.region_min_pixels", compute_regions, "min_pixels"),
    ("pipeline.workers", register_sequence, "workers"),
    ("pipeline.full_optimise_every", resume_registration, "full_optimise_every"),
    ("pipeline.workers", build_region_table, "workers"),
    ("seed", register_sequence, "seed"),
    ("seed", segment_view, "seed"),
    ("seed", detect_target, "seed"),
    ("seed", build_region_table, "seed"),
]

SAME_NAME = {  # sections whose fields are keywords of one function by the same name
    "registration": register_sequence,
    "segmentation": segment_view,
    "detection": detect_target,
    "inference.rules": rules_support,
    "mapping": build_region_table,
    "verify": check_support,
}

# mismatches in functions outside the pipeline's files, each to be settled where the function lives
KNOWN = {
}


def _value(path: str):
    obj = CONFIG
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _section(path: str):
    return _value(path) if path else CONFIG


def _table() -> list[tuple[str, object, str]]:
    rows = list(RENAMED)
    renamed = {field for field, _, _ in RENAMED}
    for section, fn in SAME_NAME.items():
        for name in type(_section(section)).model_fields:
            field = f"{section}.{name}"
            if field not in renamed and field not in NOT_KEYWORDS:
                rows.append((field, fn, name))
    return rows


def _params(rows):
    out = []
    for field, fn, keyword in rows:
        known = KNOWN.get((field, fn.__name__))
        marks = [pytest.mark.xfail(strict=True, reason=known)] if known else []
        out.append(pytest.param(field, fn, keyword, marks=marks, id=f"{field}->{fn.__name__}.{keyword}"))
    return out


@pytest.mark.parametrize("field, fn, keyword", _params(_table()))
def test_config_default_is_the_function_default(field, fn, keyword):
    params = inspect.signature(fn).parameters
    assert keyword in params, f"{fn.__module__}.{fn.__name__} has no keyword {keyword!r} for {field}"
    default = params[keyword].default
    assert default is not inspect.Parameter.empty, f"{fn.__name__}({keyword}) has no default"
    value = _value(field)
    assert (tuple(value) if isinstance(value, (list, tuple)) else value) == \
        (tuple(default) if isinstance(default, (list, tuple)) else default), \
        f"{field} = {value!r} but {fn.__name__}({keyword}={default!r})"


def test_every_stage_field_is_in_the_table():
    """A new config field must say which keyword it feeds (or that it feeds none)."""
    covered = {field for field, _, _ in _table()} | NOT_KEYWORDS
    fields = {"seed"}
    for section in Config.model_fields:
        if section == "seed":
            continue
        for name in type(_section(section)).model_fields:
            fields.add(f"{section}.{name}")
    for name in type(CONFIG.inference.rules).model_fields:
        fields.add(f"inference.rules.{name}")
    assert sorted(fields - covered) == []


def test_rules_section_names_every_threshold_of_procedure_2():
    keywords = {name for name, p in inspect.signature(rules_support).parameters.items()
                if p.kind is inspect.Parameter.KEYWORD_ONLY}
    assert set(type(CONFIG.inference.rules).model_fields) == keywords
