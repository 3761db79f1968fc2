"""Single-view support inference: one entry point over the three methods (rules, hierarchical, map)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from supportmap.datasets.errors import ConfigError, NotBuiltError
from supportmap.datasets.types import StructureClass, SupportRelation, View
from supportmap.inference.hierarchical import hierarchical_support, pairwise_support
from supportmap.inference.regions import Region, compute_regions
from supportmap.inference.features import depth_betas
from supportmap.inference.rules import check_rule_thresholds, rules_support
from supportmap.inference.structure import classify_structure, load_model, structure_probabilities

METHODS = ("rules", "hierarchical", "map")


@dataclass
class ViewSupport:
    """Everything single-view inference produced for one view (local region ids)."""

    regions: dict[int, Region]
    classes: dict[int, StructureClass]
    relations: list[SupportRelation]
    classifier_calls: int = 0


def _support_model(model: dict | None) -> dict:
    """The given support model, or the shipped models/support_mlp.npz."""
    return load_model("support_mlp") if model is None else model


def load_models(folder: str | Path | None) -> tuple[dict | None, dict | None]:
    """The support and structure models of a ``supportmap train`` output folder (None, None = the shipped ones)."""
    if folder is None:
        return None, None
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: inference.models is not a folder (it should hold support_mlp.npz and "
                          "structure.npz from `supportmap train`)")
    return load_model("support_mlp", folder / "support_mlp.npz"), load_model("structure", folder / "structure.npz")


def rules_params(model: dict | None) -> dict:
    """f_depth's logistic (beta_1, beta_2 of eq. 2.2) for Procedure 2: the support model's, else the defaults."""
    try:
        m = _support_model(model)
    except NotBuiltError:  # no trained model: features.DEPTH_BETA1, DEPTH_BETA2
        m = None
    beta1, beta2 = depth_betas(m)
    return {"beta1": beta1, "beta2": beta2}


def infer_support_calls(regions: dict[int, Region], classes: dict[int, StructureClass], method: str = "rules",
                        target: int | None = None, model: dict | None = None,
                        structure_model: dict | None = None,
                        rule_thresholds: dict | None = None) -> tuple[list[SupportRelation], int]:
    """Like ``infer_support`` but also returns the number of support-classifier calls."""
    thresholds = check_rule_thresholds(rule_thresholds)
    if method == "rules":
        # given thresholds win over the model's learned f_depth logistic (beta1, beta2)
        return rules_support(regions, classes, **{**rules_params(model), **thresholds}), 0
    if method == "hierarchical":
        m = _support_model(model)
        if target is not None:
            return hierarchical_support(regions, classes, target, m)
        return pairwise_support(regions, classes, m)
    if method == "map":
        from supportmap.inference.map_lp import map_support  # scipy's MILP solver: imported only when used

        m = _support_model(model)
        try:
            ids, prob = structure_probabilities(regions, structure_model)
        except NotBuiltError:  # no structure model: trust the given classes
            prob = None
        rels, _ = map_support(regions, classes, m, class_prob=prob)
        n = len(regions)
        floor_seen = any(c == StructureClass.FLOOR for c in classes.values())
        return rels, n * (n - 1) + (0 if floor_seen else n)  # every region against every candidate
    raise ConfigError(f"unknown support inference method {method!r}; choose one of {', '.join(METHODS)}")


def infer_support(regions: dict[int, Region], classes: dict[int, StructureClass], method: str = "rules",
                  target: int | None = None, model: dict | None = None,
                  rule_thresholds: dict | None = None) -> list[SupportRelation]:
    """Support relations [R_i, S_i, T_i] among ``regions`` (local ids; supporter 0 = the unseen floor).

    method: "rules" (Procedure 2), "hierarchical" (3.1.3; breadth-first from ``target``, or the
    classifier over all pairs when target is None) or "map" (3.1.1, one supporter per region).
    rule_thresholds: Procedure 2's thresholds by their ``rules_support`` names (rules.RULE_THRESHOLDS);
    None, or a None value, = the default (beta1, beta2: the support model's). An unknown name raises ConfigError.
    """
    return infer_support_calls(regions, classes, method, target, model, rule_thresholds=rule_thresholds)[0]


def infer_view_support(view: View, labels: np.ndarray, method: str = "hierarchical", up: np.ndarray | None = None,
                       target: int | None = None, model: dict | None = None,
                       structure_model: dict | None = None, max_points: int = 2000,
                       rule_thresholds: dict | None = None, boundary_px: int = 2, band_px: int = 6,
                       baseline_tol: float = 0.01, region_min_pixels: int = 20) -> ViewSupport:
    """Regions, structure classes and support relations of one view from its label image.

    model / structure_model: None = the shipped models; max_points: 3D points kept per region;
    rule_thresholds: Procedure 2's thresholds by name (see ``infer_support``), checked before any work;
    boundary_px, band_px, baseline_tol, region_min_pixels: the region geometry's (``compute_regions``'
    boundary_px, band_px, baseline_tol, min_pixels).
    """
    check_rule_thresholds(rule_thresholds)
    regions = compute_regions(view, labels, up=up, max_points=max_points, boundary_px=boundary_px, band_px=band_px,
                              baseline_tol=baseline_tol, min_pixels=region_min_pixels)
    classes = classify_structure(regions, structure_model)
    relations, calls = infer_support_calls(regions, classes, method, target, model, structure_model,
                                           rule_thresholds)
    return ViewSupport(regions, classes, relations, calls)
