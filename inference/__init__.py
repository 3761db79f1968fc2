"""supportmap.inference stage."""
