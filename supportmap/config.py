"""Typed configuration: one pydantic model per stage, nested in one root, loadable from YAML.

Algorithms never see these objects: the pipeline turns each section into plain
keyword arguments (``section.model_dump()``) for the stage's functions. Every
result folder gets the resolved config written beside it (config.yaml).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from supportmap.datasets.errors import ConfigError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a misspelt key is an error, not silently ignored


class RegistrationConfig(_Section):
    """Registration stage (registration/)."""

    backend: Literal["sift-icp", "kiss-icp", "colmap"] = "sift-icp"
    voxel_size: float = Field(0.01, description="ICP voxel size in metres (Kinect noise ~1 cm at 2 m)")
    sift_features: int = Field(2000, description="SIFT keypoints per view")
    ratio_test: float = Field(0.75, description="Lowe's ratio test")
    ransac_iterations: int = Field(1000, description="RANSAC hypotheses over Kabsch fits")
    ransac_threshold: float = Field(0.02, description="3D inlier distance for RANSAC, metres")
    min_inliers: int = Field(20, description="a pair with fewer RANSAC inliers is failed")
    min_fitness: float = Field(0.3, description="a pair with lower ICP fitness is failed")
    colored_icp: bool = Field(False, description="use coloured ICP instead of point-to-plane")
    map_voxel_size: float = Field(0.005, description="voxel size of the fused map.ply")
    seed: int = 0


class SegmentationConfig(_Section):
    """Per-view regions (inference/segmentation)."""

    regions: Literal["segment", "labels"] = "segment"
    min_region_pixels: int = Field(200, description="regions smaller than this are dropped")


class InferenceConfig(_Section):
    """Per-view support inference (inference/)."""

    method: Literal["rules", "hierarchical", "map"] = "rules"


class MappingConfig(_Section):
    """Region mapping across views (multiview/)."""

    evidence: Literal["sift", "geometric", "both"] = "both"


class FusionConfig(_Section):
    """Global support matrix (multiview/fusion)."""

    partial_support_margin: float = Field(0.2, description="rival supporters within this fraction of the "
                                          "top frequency are kept as partial support (thesis 4.4.2)")


class PipelineConfig(_Section):
    """Pipeline-level choices (supportmap/pipeline.py)."""

    use_given_poses: bool = Field(False, description="take poses.txt as they are instead of registering "
                                  "(off by default so that registration is always exercised and measured)")


class OutputConfig(_Section):
    """What the result folder holds."""

    overlays: bool = True
    report: bool = True
    map: bool = Field(True, description="write the fused map.ply (an empty cloud when off)")
    map_stride: int = Field(2, ge=1, description="use every n-th pixel for map.ply: at 1 m a Kinect pixel "
                            "covers ~2 mm, so 2 still fills the 5 mm voxels of registration.map_voxel_size")


class Config(_Section):
    """The root configuration of a supportmap run."""

    registration: RegistrationConfig = RegistrationConfig()
    segmentation: SegmentationConfig = SegmentationConfig()
    inference: InferenceConfig = InferenceConfig()
    mapping: MappingConfig = MappingConfig()
    fusion: FusionConfig = FusionConfig()
    pipeline: PipelineConfig = PipelineConfig()
    output: OutputConfig = OutputConfig()
    seed: int = 0


def load_config(path: str | Path | None = None, **overrides: dict) -> Config:
    """Load a YAML config (missing keys take their defaults); ``overrides`` are section dicts (or top-level scalars)."""
    data: dict = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: config file does not exist")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: must hold a mapping of sections")
    for section, values in overrides.items():
        if isinstance(values, dict):
            current = data.get(section)
            data[section] = {**(current if isinstance(current, dict) else {}), **values}
        else:  # a top-level scalar such as ``seed``
            data[section] = values
    for section, values in list(data.items()):
        if values is None and section in Config.model_fields:
            data[section] = {}  # "registration:" with nothing under it means the defaults
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        where = f"{path}: " if path else ""
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"{where}invalid config: {problems}") from None


def dump_config(config: Config, path: str | Path) -> None:
    """Write the resolved config as YAML."""
    Path(path).write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
