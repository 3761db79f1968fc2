"""Loaders for external RGB-D formats (TUM, 7-Scenes, Redwood, OSD PCD, LabelMe, NYU v2)."""
