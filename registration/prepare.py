"""Per-view preparation (registration step 1): each view's clouds and features, once, and what it lacks.

Every later stage reads a view's data from the ``PreparedViews`` built here, so nothing is computed
twice; ``register_view_pair`` is the one way a stage registers two prepared views by SIFT.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from supportmap.datasets.types import View
from supportmap.registration.consistency import grid_surface
from supportmap.registration.diagnosis import ViewEvidence, view_problems
from supportmap.registration.features import ViewFeatures, view_features
from supportmap.registration.icp import IcpTarget, icp_target
from supportmap.registration.pairwise import PairReport, icp_source, register_pair, view_cloud
from supportmap.registration.photometric import prepare_source
from supportmap.registration.settings import RegistrationSettings, sift_keywords
from supportmap.registration.threads import parallel_map_two


@dataclass
class PreparedViews:
    """Per view: SIFT features, registration cloud, ICP source (and k-d tree target), colour-check surface,
    photometric source, and the evidence of what it brings (``ViewEvidence``)."""

    feats: list[ViewFeatures]
    clouds: list
    sources: list
    targets: list[IcpTarget] | None   # None unless the scipy ICP solver builds them (settings.uses_icp_targets)
    surfaces: list                    # consistency.grid_surface, or None entries when the colour check is off
    photo_sources: list               # photometric.prepare_source, or None entries unless sparse photometric
    evidence: ViewEvidence

    @property
    def unusable(self) -> set[int]:
        """Views that take no part in registration (no depth points, impossible intrinsics)."""
        return {k for k, why in enumerate(self.evidence.problems) if why}


def prepare_views(views: list[View], settings: RegistrationSettings = RegistrationSettings(),
                  seconds: dict[str, float] | None = None) -> PreparedViews:
    """Clouds and features of every view, and what each view lacks (``seconds``: "features", "clouds").

    Each view's cloud work runs beside the SIFT of others (OpenCV releases the GIL); "features" is the
    time until the last SIFT is done, "clouds" the cloud work left after it.
    """
    t = time.perf_counter()
    s = settings
    sparse_photometric = s.photometric is True and s.photometric_solver == "sparse"
    sift = sift_keywords(s)

    def features(v: View) -> ViewFeatures:
        return view_features(v, **sift)   # begun early by ``features.start_features`` when the caller did

    def view_data(v: View) -> tuple:
        cloud = view_cloud(v, s.voxel_size, s.cloud_stride, s.max_depth)
        return (cloud, icp_source(cloud, s.icp_points), icp_target(cloud) if s.uses_icp_targets else None,
                grid_surface(v) if s.colour_factor > 0 else None,
                prepare_source(v) if sparse_photometric else None)

    feats, t_features, per_view = parallel_map_two(features, view_data, views, s.workers)
    clouds, sources, targets, surfaces, photo_sources = (list(x) for x in zip(*per_view))
    if seconds is not None:
        seconds["features"] = t_features
        seconds["clouds"] = time.perf_counter() - t - t_features
    cloud_points = [len(c.points) for c in clouds]
    n_features = [len(f.points) for f in feats]
    problems = view_problems(views, cloud_points, s.min_view_points)
    judged = [k for k in range(len(views)) if not problems[k] and n_features[k] >= s.min_features]
    evidence = ViewEvidence(problems, cloud_points, n_features, judged, s.min_view_points, s.min_features)
    return PreparedViews(feats, clouds, sources, targets if s.uses_icp_targets else None, surfaces,
                         photo_sources, evidence)


def register_view_pair(views: list[View], prepared: PreparedViews, i: int, j: int, keywords: dict) -> PairReport:
    """``register_pair`` of prepared views i and j (``keywords``: ``settings.pair_keywords``), or a failed report
    naming the view that cannot take part."""
    problems = prepared.evidence.problems
    bad = next((k for k in (i, j) if problems[k]), None)
    if bad is not None:
        return PairReport(i, j, reason=f"view {views[bad].name or bad} {problems[bad]}")
    p = prepared
    return register_pair(i, j, p.feats[i], p.feats[j], p.clouds[i], p.sources[j], view_i=views[i],
                         target_icp=None if p.targets is None else p.targets[i], **keywords)
