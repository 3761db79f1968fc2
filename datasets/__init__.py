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
    "LOADERS",
    "ObjectInfo",
    "SceneAnnotations",
    "Sequence",
    "SequenceLoader",
    "StructureClass",
    "SupportMapError",
    "SupportRelation",
    "SupportType",
    "View",
    "detect_format",
    "load_sequence",
]

_FROM_REGISTRY = ("LOADERS", "SequenceLoader", "detect_format", "load_sequence")


def __getattr__(name: str):
    """Import the loader registry on first use, so ``import supportmap.datasets`` stays light (no OpenCV)."""
    if name in _FROM_REGISTRY:
        from supportmap.datasets import registry

        return getattr(registry, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
