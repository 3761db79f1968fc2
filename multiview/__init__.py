"""supportmap.multiview stage."""
