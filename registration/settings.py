"""RegistrationSettings: every number and switch of ``register_sequence``, named once, with its default.

The defaults are those of ``RegistrationConfig`` (supportmap/config.py), where each one's source is
noted. ``RegistrationSettings.from_keywords`` is the one way in from keywords and refuses a misspelt
one; the small factories below turn the settings into the plain keyword arguments of the
algorithms (``register_pair``, SIFT), naming every field, so the algorithms never see this object.
"""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass

from supportmap.datasets.errors import ConfigError
from supportmap.datasets.types import View

BACKENDS = ("sift-icp", "kiss-icp", "colmap")


@dataclass(frozen=True)
class RegistrationSettings:
    """The settings of one registration (``register_sequence``'s keywords); see RegistrationConfig for sources."""

    backend: str = "sift-icp"
    # per-view preparation
    voxel_size: float = 0.01
    sift_features: int = 1500
    sift_scale: float = 0.5
    cloud_stride: int = 4
    icp_points: int = 5000
    max_depth: float = 2.5
    min_view_points: int = 100
    # pairwise registration
    ratio_test: float = 0.75
    relaxed_ratio_test: float = 0.9
    ransac_iterations: int = 1000
    ransac_threshold: float = 0.02
    min_inliers: int = 10
    min_fitness: float = 0.2
    max_violation: float = 0.15
    colored_icp: bool = False
    icp_stages: tuple[float, ...] = (4.0, 1.5)
    ransac_models: int = 3
    icp_iterations: int = 30
    icp_solver: str = "scipy"
    icp_tolerance: tuple[float, float] = (1e-4, 1e-5)
    extra_edges: int = 0
    # fallbacks and checks
    global_fallback: bool = True
    colmap_fallback: bool = False
    overlap_bridges: bool = True
    colour_factor: float = 4.0
    min_confirming_matches: int = 3
    levelled_views: int = 12
    # refinement
    photometric: bool | str = "auto"
    photometric_solver: str = "sparse"
    wide_refine_deg: float = 40.0
    # pose graph and its checks
    overlap_edges: int = 2
    min_overlap: float = 0.3
    overlap_iterations: int = 20
    check_intrinsics: bool = True
    wide_angle_deg: float = 60.0
    # gravity
    gravity: bool = True
    gravity_voxel_size: float = 0.04
    gravity_vector: tuple[float, float, float] | None = None
    camera_pose: str | object | None = None   # a file name or a 4x4 array
    # threads and randomness
    workers: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        """Refuse a backend, solver or photometric switch that does not exist (ConfigError naming the choices)."""
        if self.backend not in BACKENDS:
            raise ConfigError(f"unknown registration backend {self.backend!r} (choose one of {', '.join(BACKENDS)})")
        if self.icp_solver not in ("scipy", "open3d"):
            raise ConfigError(f"unknown ICP solver {self.icp_solver!r} (choose scipy or open3d)")
        if self.photometric_solver not in ("sparse", "open3d"):
            raise ConfigError(f"unknown photometric solver {self.photometric_solver!r} (choose sparse or open3d)")
        if self.photometric != "auto" and not isinstance(self.photometric, bool):
            raise ConfigError(f"photometric must be true, false or 'auto', not {self.photometric!r}")

    @classmethod
    def from_keywords(cls, **keywords) -> RegistrationSettings:
        """The settings of these keywords (the rest at their defaults); ConfigError naming any unknown keyword."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = [k for k in keywords if k not in names]
        if unknown:
            hints = []
            for k in unknown:
                close = difflib.get_close_matches(k, names, n=1)
                hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise ConfigError(f"register_sequence: unknown keyword{'s' if len(unknown) > 1 else ''} "
                              f"{', '.join(hints)}; the keywords are the fields of RegistrationSettings "
                              "(registration/settings.py)")
        return cls(**keywords)

    def for_views(self, views: list[View]) -> RegistrationSettings:
        """These settings with ``photometric="auto"`` decided: on when every view's colour and depth are registered."""
        if self.photometric != "auto":
            return self
        return dataclasses.replace(self, photometric=all(v.intrinsics.depth_registered for v in views))

    @property
    def icp_backend(self) -> str:
        """The ICP of the pairs: KISS-ICP's for the kiss-icp backend, else Open3D's (or our scipy solver)."""
        return "kiss-icp" if self.backend == "kiss-icp" else "open3d"

    @property
    def uses_icp_targets(self) -> bool:
        """Whether each view's ICP k-d tree is built once (``icp.icp_target``): scipy point-to-plane ICP."""
        return self.icp_solver == "scipy" and self.backend == "sift-icp" and not self.colored_icp

    @property
    def min_features(self) -> int:
        """SIFT keypoints a view needs to be judged by SIFT.

        A pair needs ``min_inliers`` RANSAC inliers among its matches, and neighbouring generated views
        match about a sixth of their keypoints: fewer than 3 times ``min_inliers`` rarely register.
        """
        return 3 * self.min_inliers


def sift_keywords(s: RegistrationSettings) -> dict:
    """Keywords of ``features.extract_features``."""
    return dict(n_features=s.sift_features, scale=s.sift_scale)


def pair_keywords(s: RegistrationSettings) -> dict:
    """Keywords of ``pairwise.register_pair`` (SIFT + RANSAC + ICP of one pair)."""
    return dict(voxel_size=s.voxel_size, ratio_test=s.ratio_test, ransac_iterations=s.ransac_iterations,
                ransac_threshold=s.ransac_threshold, min_inliers=s.min_inliers, min_fitness=s.min_fitness,
                colored_icp=s.colored_icp, seed=s.seed, icp_backend=s.icp_backend, icp_stages=s.icp_stages,
                max_violation=s.max_violation, ransac_models=s.ransac_models, icp_iterations=s.icp_iterations,
                icp_tolerance=s.icp_tolerance)


def relaxed_pair_keywords(s: RegistrationSettings) -> dict:
    """Keywords of the second try of a failed neighbour pair: a looser ratio test, five times the RANSAC hypotheses."""
    return dict(pair_keywords(s), ratio_test=s.relaxed_ratio_test, ransac_iterations=5 * s.ransac_iterations)


def pose_graph_keywords(s: RegistrationSettings) -> dict:
    """Keywords of ``posegraph.pose_graph_poses`` (its extra overlap edges and the edge check)."""
    return dict(voxel_size=s.voxel_size, min_fitness=s.min_fitness, colored_icp=s.colored_icp,
                max_violation=s.max_violation, icp_stages=s.icp_stages, icp_backend=s.icp_backend,
                overlap_edges=s.overlap_edges, min_overlap=s.min_overlap, workers=s.workers,
                overlap_iterations=s.overlap_iterations, icp_tolerance=s.icp_tolerance)


def gravity_keywords(s: RegistrationSettings) -> dict:
    """Keywords of ``gravity.align_gravity``."""
    return dict(enabled=s.gravity, gravity_vector=s.gravity_vector, camera_pose=s.camera_pose,
                voxel_size=s.gravity_voxel_size, seed=s.seed)
