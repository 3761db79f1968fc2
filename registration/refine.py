"""Refinement (registration step 4): wide pairs levelled and refined projectively, neighbours photometrically.

Both keep a pair's transform unless the refinement explains the views better; neither adds or fails pairs.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from supportmap.datasets.types import View
from supportmap.registration.levelled import level_view, refine_wide_pair, surface_grid
from supportmap.registration.metrics import rotation_angle_deg
from supportmap.registration.pairwise import PairReport, photometric_refine
from supportmap.registration.photometric import photometric_refine_sparse
from supportmap.registration.prepare import PreparedViews
from supportmap.registration.settings import RegistrationSettings
from supportmap.registration.threads import parallel_map

log = logging.getLogger(__name__)


def refine_wide(views: list[View], pairs: list[PairReport], clouds: list, sources: list, min_deg: float,
                seed: int, sample: int = 800) -> None:
    """Level and projectively refine, in place, the successful pairs turned more than ``min_deg``.

    Nearest-neighbour ICP biases pairs 60-115 degrees apart by centimetres; with both views level on
    their support planes the projective refinement (``levelled.refine_wide_pair``) does not.
    """
    wide = [p for p in pairs if not p.failed and not p.method.startswith("levelled")
            and rotation_angle_deg(p.transform[:3, :3]) > min_deg]
    cache: dict[int, tuple] = {}
    for p in wide:
        for k in (p.i, p.j):
            if k not in cache:
                lev = level_view(clouds[k], seed=seed)
                pts = np.asarray(sources[k].points)
                grid = surface_grid(views[k]) if lev is not None else None
                cache[k] = (lev, grid, pts[:: max(1, len(pts) // sample)])
        (li, gi, pi), (lj, gj, pj) = cache[p.i], cache[p.j]
        if li is not None and lj is not None:
            t = refine_wide_pair(views[p.i], views[p.j], li, lj, gi, gj, p.transform, pi, pj)
            if t is not p.transform:
                p.transform, p.method = t, p.method + "-levelled"


def refine_photometric(views: list[View], pairs: list[PairReport], photo_sources: list, solver: str = "sparse",
                       workers: int = 1) -> None:
    """Refine, in place, the neighbouring pairs' transforms by direct photometric alignment.

    ``solver``: "sparse" (``photometric.photometric_refine_sparse``, on ``photo_sources``) or "open3d"
    (Open3D's dense RGB-D odometry). All readings up to the sensor's 4 m: the colour term is not hurt by
    depth noise as ICP is. A pair keeps its ICP transform when the refinement moves too far or fails.
    """
    n = len(views)
    near = [p for p in pairs if not p.failed and (p.j == p.i + 1 or (p.i, p.j) == (n - 1, 0))]

    def refine(p: PairReport) -> tuple[np.ndarray, bool, str]:
        if solver == "sparse":
            r = photometric_refine_sparse(views[p.i], views[p.j], p.transform, source=photo_sources[p.j])
            return r.transform, r.kept, r.reason
        tr, kept = photometric_refine(views[p.i], views[p.j], p.transform)
        return tr, kept, "" if kept else "Open3D's odometry moved too far or failed"

    for p, (tr, kept, why) in zip(near, parallel_map(refine, near, workers)):
        if kept:
            p.transform, p.method = tr, p.method + "-photometric"
        else:
            log.debug("pair %d-%d keeps its ICP transform: %s", p.i, p.j, why)


def refine_pairs(views: list[View], prepared: PreparedViews, pairs: list[PairReport],
                 settings: RegistrationSettings = RegistrationSettings(),
                 seconds: dict[str, float] | None = None) -> None:
    """The refinement steps the settings ask for, in place (``seconds``: "wide_refine", "photometric").

    Wide pairs (more than ``wide_refine_deg``: SIFT's relaxed matches, FPFH) in captures small enough for
    the levelled search; then the neighbours photometrically when ``photometric`` is on.
    """
    s, seconds = settings, {} if seconds is None else seconds
    if s.levelled_views and len(views) <= s.levelled_views:
        t = time.perf_counter()
        refine_wide(views, pairs, prepared.clouds, prepared.sources, s.wide_refine_deg, s.seed)
        seconds["wide_refine"] = time.perf_counter() - t
    if s.photometric is True:
        t = time.perf_counter()
        refine_photometric(views, pairs, prepared.photo_sources, s.photometric_solver, s.workers)
        seconds["photometric"] = time.perf_counter() - t
