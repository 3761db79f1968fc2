"""Fallbacks (registration step 3): pairs for the neighbours SIFT could not register and the views still apart.

In order, each judged by the colour check: relaxed SIFT matching and the next-but-one view for failed
neighbours; pairs chosen by SIFT overlap across the groups of views still apart; the levelled
wide-baseline search (small captures); FPFH global registration confirmed by SIFT matches.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from supportmap.datasets.types import View
from supportmap.registration.consistency import colour_outliers, match_agreement, pair_colour_agreement
from supportmap.registration.features import ViewFeatures, match_features
from supportmap.registration.levelled import level_view, register_pair_levelled, surface_grid
from supportmap.registration.pairwise import PairReport, register_pair_global
from supportmap.registration.posegraph import connected_views
from supportmap.registration.prepare import PreparedViews, register_view_pair
from supportmap.registration.settings import RegistrationSettings, pair_keywords, relaxed_pair_keywords
from supportmap.registration.threads import parallel_map

log = logging.getLogger(__name__)


def is_neighbour(p: PairReport, n: int) -> bool:
    """Whether a pair links views next to each other in capture order (or closes the loop, last -> first)."""
    return abs(p.j - p.i) == 1 or (p.i, p.j) == (n - 1, 0)


def views_apart(n: int, pairs: list[PairReport], i: int, j: int) -> bool:
    """True when views i and j are not connected by successful pairs."""
    return not any(i in c and j in c for c in connected_views(n, pairs))


def pair_colour(views: list[View], p: PairReport, surfaces: list | None = None,
                cache: dict | None = None) -> float | None:
    """``pair_colour_agreement`` of a pair, or its score in ``cache`` (id -> (pair, transform, score)) when current."""
    hit = None if cache is None else cache.get(id(p))
    if hit is not None and hit[0] is p and hit[1] is p.transform:
        return hit[2]
    surf = None if surfaces is None else (surfaces[p.i], surfaces[p.j])
    return pair_colour_agreement(views[p.i], views[p.j], p.transform, surfaces=surf)


def colour_check(views: list[View], pairs: list[PairReport], factor: float, known: dict | None = None,
                 prior_median: float | None = None, workers: int = 1, surfaces: list | None = None,
                 cache: dict | None = None) -> dict[tuple[int, int], float | None]:
    """Colour agreement of the successful ``pairs``; outliers against the median (with ``known``) fail in place.

    A pair whose aligned colours disagree is a wrong alignment or a view of another scene.
    ``prior_median``, when given, is the level judged against instead of the median of the scores
    (which needs at least 3 of them); ``surfaces``: each view's ``grid_surface``, computed once;
    ``cache``: scores computed as the pairs were registered (``pair_colour``). ``factor`` 0 = off.
    """
    if factor <= 0:
        return {}
    good = [p for p in pairs if not p.failed]
    scores = {(p.i, p.j): sc for p, sc in zip(good, parallel_map(
        lambda p: pair_colour(views, p, surfaces, cache), good, workers))}
    pool = [v for v in {**(known or {}), **scores}.values() if v is not None]
    if len(pool) < 3 and prior_median is None:
        return scores
    median = float(np.median(pool)) if prior_median is None else prior_median
    bad = colour_outliers(scores, median, factor)
    for p in pairs:
        if (p.i, p.j) in bad:
            p.failed = True
            p.reason = (f"colours disagree after alignment ({bad[p.i, p.j]:.2f} of the shared points, "
                        f"median {median:.2f})")
    return {k: v for k, v in scores.items() if k not in bad}


def retry_relaxed(views: list[View], prepared: PreparedViews, pairs: list[PairReport],
                  settings: RegistrationSettings = RegistrationSettings()) -> list[PairReport]:
    """``pairs`` with each failed neighbour pair tried again with looser matching (kept when it succeeds)."""
    n, out = len(views), list(pairs)
    retry = [idx for idx, p in enumerate(out) if p.failed and is_neighbour(p, n)]
    relaxed = relaxed_pair_keywords(settings)
    tries = parallel_map(lambda idx: register_view_pair(views, prepared, out[idx].i, out[idx].j, relaxed), retry,
                         settings.workers)
    for idx, q in zip(retry, tries):
        if not q.failed:
            q.method += "-relaxed"
            out[idx] = q
    return out


def next_but_one(views: list[View], prepared: PreparedViews, pairs: list[PairReport],
                 settings: RegistrationSettings = RegistrationSettings()) -> list[PairReport]:
    """``pairs`` and, for each failed pair i -> i+1, the pair i -> i+2 when not tried yet."""
    n, out = len(views), list(pairs)
    done = {(p.i, p.j) for p in pairs}
    keywords = pair_keywords(settings)
    for p in [p for p in pairs if p.failed and p.j == p.i + 1]:
        k = p.i + 2
        if k < n and (p.i, k) not in done:
            out.append(register_view_pair(views, prepared, p.i, k, keywords))
            done.add((p.i, k))
    return out


def bridge_candidates(feats: list[ViewFeatures], comps: list[set[int]], ratio_test: float = 0.75, per_view: int = 2,
                      min_matches: int = 12, max_matchings: int = 4000) -> list[tuple[int, int]]:
    """Pairs across connected components, chosen by overlap (SIFT match count), best first.

    When adjacent pairs fail (views not in capture order, a gap in the capture), views are
    linked to the views they overlap most, whatever their file order. Each view outside the
    largest component is matched against every view in other components, within
    ``max_matchings`` matchings; each keeps its ``per_view`` best partners.
    """
    comp_of = {v: c for c, comp in enumerate(comps) for v in comp}
    scored: dict[tuple[int, int], int] = {}
    budget = max_matchings
    for c, comp in enumerate(comps[1:], start=1):
        for b in sorted(comp):
            cands = []
            for a in sorted(comp_of):
                if comp_of[a] == c or budget <= 0:
                    continue
                budget -= 1
                cands.append((len(match_features(feats[b], feats[a], ratio_test)), a))
            for count, a in sorted(cands, reverse=True)[:per_view]:
                if count >= min_matches:
                    key = (min(a, b), max(a, b))
                    scored[key] = max(scored.get(key, 0), count)
    return sorted(scored, key=lambda ij: -scored[ij])


def overlap_bridges(views: list[View], prepared: PreparedViews, pairs: list[PairReport], scores: dict,
                    settings: RegistrationSettings = RegistrationSettings(), rounds: int = 3) -> list[PairReport]:
    """``pairs`` and the successful pairs across the groups of views still apart, chosen by SIFT overlap.

    Views not in capture order, or a gap in the capture: up to ``rounds`` rounds of ``bridge_candidates``,
    each judged by the colour check (``scores``, the colour agreements so far, is updated).
    """
    n, out = len(views), list(pairs)
    keywords = pair_keywords(settings)
    for _ in range(rounds):
        comps = connected_views(n, out)
        if len(comps) == 1:
            break
        done = {(p.i, p.j) for p in out} | {(p.j, p.i) for p in out}
        todo = [ij for ij in bridge_candidates(prepared.feats, comps, settings.ratio_test) if ij not in done]
        found = [q for q in parallel_map(lambda ij: register_view_pair(views, prepared, *ij, keywords), todo,
                                         settings.workers) if not q.failed]
        for q in found:
            q.method += "-overlap"
        out += found
        scores.update(colour_check(views, found, settings.colour_factor, scores, surfaces=prepared.surfaces))
        if not any(not q.failed for q in found):
            break
    return out


def levelled_bridges(views: list[View], pairs: list[PairReport], prepared: PreparedViews, circular: bool,
                     settings: RegistrationSettings = RegistrationSettings()) -> list[PairReport]:
    """Levelled wide-baseline pairs: the failed neighbours, then across the groups of views still apart,
    nearest in capture order first.

    Both views are levelled on their support plane and yaw and shift searched exhaustively
    (``levelled.register_pair_levelled``). Every pair across groups is a candidate (the capture is
    small); after each batch of ``workers`` pairs the groups are recomputed, and pairs within one
    group are no longer tried. Returns the pairs tried.
    """
    n, s, unusable = len(views), settings, prepared.unusable
    clouds, sources, targets = prepared.clouds, prepared.sources, prepared.targets
    levels: dict[int, object] = {}
    grids: dict[int, object] = {}

    def level(k: int) -> tuple:
        lev = level_view(clouds[k], seed=s.seed)
        return lev, surface_grid(views[k]) if lev is not None else None

    def prepare(batch: list[tuple[int, int]]) -> None:
        ks = sorted({k for ij in batch for k in ij} - set(levels))
        for k, (lev, grid) in zip(ks, parallel_map(level, ks, s.workers)):
            levels[k], grids[k] = lev, grid

    def one(ij: tuple[int, int]) -> PairReport:
        i, j = ij
        flat = next((k for k in (i, j) if levels[k] is None), None)
        if flat is not None:
            return PairReport(i, j, method="levelled",
                              reason=f"view {views[flat].name or flat} shows no support plane to level the pair on")
        return register_pair_levelled(i, j, views[i], views[j], levels[i], levels[j], clouds[i], clouds[j],
                                      sources[j], grids[i], grids[j], voxel_size=s.voxel_size,
                                      min_fitness=s.min_fitness, max_violation=s.max_violation,
                                      target_icp=None if targets is None else targets[i],
                                      icp_tolerance=s.icp_tolerance)

    tried: set[tuple[int, int]] = {(p.i, p.j) for p in pairs if not p.method.startswith("sift")}
    # first the neighbours SIFT could not register in a circular capture (its loop stays closed, so that one
    # wrong edge has others to disagree with), then pairs across the groups still apart
    failed = {(p.i, p.j) for p in pairs if p.failed} - {(p.i, p.j) for p in pairs if not p.failed}
    near = [(p.i, p.j) for p in pairs if (p.i, p.j) in failed and not {p.i, p.j} & unusable
            and (p.j == p.i + 1 or (circular and (p.i, p.j) == (n - 1, 0)))]
    near = list(dict.fromkeys(near))
    if not circular:
        # without a known capture order a file neighbour may be a view from the far side: only pairs that
        # link views still apart are tried (below)
        near = []
    tried.update(near)
    prepare(near)
    found: list[PairReport] = parallel_map(one, near, s.workers)
    while True:
        comps = connected_views(n, pairs + found)
        if len(comps) == 1:
            break
        comp_of = {v: c for c, comp in enumerate(comps) for v in comp}
        todo = sorted(((i, j) for i in range(n) for j in range(i + 1, n)
                       if comp_of[i] != comp_of[j] and (i, j) not in tried and not {i, j} & unusable),
                      key=lambda ij: (min(ij[1] - ij[0], n - ij[1] + ij[0]), ij))
        if not todo:
            break
        batch = todo[:max(1, s.workers)]
        tried.update(batch)
        prepare(batch)
        found += parallel_map(one, batch, s.workers)
    return found


def global_fallbacks(views: list[View], prepared: PreparedViews, pairs: list[PairReport], scores: dict,
                     settings: RegistrationSettings = RegistrationSettings()) -> list[PairReport]:
    """``pairs`` with each failed neighbour pair whose views are still apart replaced by its FPFH global
    registration, when its colours agree and (views with SIFT features) SIFT matches confirm it.

    A rejected FPFH alignment replaces the pair too, so that its reason (colours, no SIFT match) is reported.
    """
    n, s, out = len(views), settings, list(pairs)
    judged = set(prepared.evidence.judged)
    for idx, p in enumerate(list(out)):
        if not (p.failed and abs(p.j - p.i) == 1 and views_apart(n, out, p.i, p.j)
                and not {p.i, p.j} & prepared.unusable):
            continue
        g = register_pair_global(p.i, p.j, prepared.clouds[p.i], prepared.clouds[p.j], s.voxel_size, s.min_fitness,
                                 s.seed, colored_icp=s.colored_icp, view_i=views[p.i], max_violation=s.max_violation)
        # geometry alone can align floors and walls of views far apart, and the other pairs of a
        # sparse capture are poor company: its colours must agree as on clean data (generated
        # views 0.94-0.98; wrong FPFH alignments of 90-108-degree views measured 0.63-0.78)
        scores.update(colour_check(views, [g], s.colour_factor, scores, prior_median=0.95,
                                   surfaces=prepared.surfaces))
        g.matches = p.matches   # the SIFT matches the pair had, for the report
        if not g.failed and p.i in judged and p.j in judged:
            # both views have SIFT features to judge by: some of their matches must agree with it
            agree, matched = match_agreement(prepared.feats[p.i], prepared.feats[p.j], g.transform,
                                             s.relaxed_ratio_test, 2 * s.ransac_threshold)
            if agree < s.min_confirming_matches:
                g.failed = True
                g.reason = (f"no SIFT match confirms the FPFH alignment ({agree} of {matched} matches "
                            f"within {200 * s.ransac_threshold:g} cm, {s.min_confirming_matches} needed)")
        if not g.failed or g.reason.startswith(("colours disagree", "no SIFT match")):   # keep the reason
            out[idx] = g
    return out


def fallback_pairs(views: list[View], prepared: PreparedViews, pairs: list[PairReport], circular: bool,
                   settings: RegistrationSettings = RegistrationSettings(), colour_cache: dict | None = None,
                   seconds: dict[str, float] | None = None) -> list[PairReport]:
    """``pairs`` with the fallbacks' pairs for the failed neighbours and the views still apart.

    ``colour_cache``: colour scores computed as the pairs were registered (``pair_colour``);
    ``seconds`` gets "levelled" when the levelled search runs.
    """
    s, n = settings, len(views)
    # looser matching, then the next-but-one view, for failed neighbours
    pairs = retry_relaxed(views, prepared, pairs, s)
    pairs = next_but_one(views, prepared, pairs, s)
    # a pair whose aligned colours disagree (a wrong alignment, or a view of another scene) is failed
    scores = colour_check(views, pairs, s.colour_factor, workers=s.workers, surfaces=prepared.surfaces,
                          cache=colour_cache)
    # views still apart (not in capture order, a gap): pairs chosen by overlap instead of file order
    if s.overlap_bridges:
        pairs = overlap_bridges(views, prepared, pairs, scores, s)
    # views still apart in a small capture: the levelled wide-baseline search, until one group remains
    if s.levelled_views and 1 < n <= s.levelled_views:
        t = time.perf_counter()
        found = levelled_bridges(views, pairs, prepared, circular, s)
        scores.update(colour_check(views, found, s.colour_factor, scores, prior_median=0.95,
                                   surfaces=prepared.surfaces))
        pairs = pairs + found
        if seconds is not None:
            seconds["levelled"] = time.perf_counter() - t
    # FPFH global registration for failed neighbours whose views are still apart
    if s.global_fallback:
        pairs = global_fallbacks(views, prepared, pairs, scores, s)
    return pairs
