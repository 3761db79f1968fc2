"""supportmap: multi-view support inference and support order from RGB-D views."""

__version__ = "0.1.0"
