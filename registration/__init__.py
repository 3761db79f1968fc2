"""supportmap.registration stage."""
