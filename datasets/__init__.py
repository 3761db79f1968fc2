"""Floor 1: the data model, loaders and writers, and the synthetic scene generator."""

from supportmap.datasets.errors import DataFormatError, SupportMapError
from supportmap.datasets.types import (
    CameraIntrinsics,
    ObjectInfo,
    SceneAnnotations,
    Sequence,
    StructureClass,
    SupportRelation,
    SupportType,
    View,
)

__all__ = [
    "CameraIntrinsics",
    "DataFormatError",
    "ObjectInfo",
    "SceneAnnotations",
    "Sequence",
    "StructureClass",
    "SupportMapError",
    "SupportRelation",
    "SupportType",
    "View",
]
