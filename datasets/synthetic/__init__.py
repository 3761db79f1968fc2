"""Physics-based synthetic clutter scenes (MuJoCo + Open3D ray casting)."""
