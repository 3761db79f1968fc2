"""supportmap.registration stage: views into one gravity-aligned frame, and the fused map.

The names below are imported on first use, so that importing one module of the package (``features``,
``tsdf``) does not import them all (open3d, scipy: about a second of start-up).
"""

import importlib

_EXPORTS = {"BACKENDS": "sequence", "RegistrationResult": "sequence", "register_sequence": "sequence",
            "PairReport": "pairwise", "register_pair": "pairwise", "estimate_gravity": "gravity",
            "fuse_map": "fusion"}

__all__ = ["BACKENDS", "PairReport", "RegistrationResult", "estimate_gravity", "fuse_map", "register_pair",
           "register_sequence"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
