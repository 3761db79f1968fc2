"""Why views are lost: what each view brings to registration, and the measured cause when views are left out."""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass

import numpy as np

from supportmap.datasets.errors import RegistrationError
from supportmap.datasets.types import View
from supportmap.registration.metrics import rotation_angle_deg
from supportmap.registration.pairwise import PairReport

log = logging.getLogger(__name__)


@dataclass
class ViewEvidence:
    """What each view brings to registration, measured once when the views are prepared."""

    problems: list[str]        # why the view cannot take part at all ("" when it can; ``view_problems``)
    cloud_points: list[int]    # points in its registration cloud
    n_features: list[int]      # SIFT keypoints with depth
    judged: list[int]          # views with the depth and features for SIFT to judge them by
    min_view_points: int       # the cloud points a view needs
    min_features: int          # the SIFT keypoints a view needs to be judged


def view_problems(views: list[View], cloud_points: list[int], min_points: int) -> list[str]:
    """Per view, why it cannot take part in registration at all ("" when it can).

    A view with impossible intrinsics (given in memory; the loaders refuse them) or with fewer than
    ``min_points`` points in its registration cloud (no depth, a blank frame) has nothing ICP or FPFH
    could align; its pairs are not attempted.
    """
    out = []
    for view, n in zip(views, cloud_points):
        why = view.intrinsics.problem()
        if why is not None:
            out.append(f"has impossible camera intrinsics: {why}")
        elif n < min_points:
            out.append(f"has too few valid depth points ({n} in its registration cloud, at least {min_points} needed)")
        else:
            out.append("")
    return out


def _name(views: list[View], k: int) -> str:
    return views[k].name or str(k)


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else 0.0


def _plural(count: int, word: str) -> str:
    return f"{count} {word}{'' if count == 1 else 's'}"


def pair_statistics(pairs: list[PairReport], min_inliers: int) -> str:
    """What the failed ``pairs`` measured: SIFT matches, RANSAC inliers, and the geometry-only alignments tried."""
    sift = [p for p in pairs if p.method.startswith("sift")]
    fpfh = [p for p in pairs if p.method.startswith("fpfh")]
    ratios = [p.inliers / p.matches for p in sift if p.matches > 0]
    ratio = f" and inlier ratio {_median(ratios):.2f}" if ratios else ""
    matched = [p for p in pairs if not p.method.startswith("levelled")] or pairs
    text = (f"median {_median([p.matches for p in matched]):.0f} SIFT matches{ratio} "
            f"over {_plural(len(matched), 'pair')}, {min_inliers} RANSAC inliers needed")
    levelled = [p for p in pairs if p.method.startswith("levelled")]
    if levelled:
        reasons = Counter(p.reason.split(" (")[0].split(":")[0] for p in levelled)
        text += (f"; {_plural(len(levelled), 'level wide-baseline alignment')} rejected: "
                 + ", ".join(f"{r} ({c})" for r, c in reasons.most_common()))
    if fpfh:
        reasons = Counter(p.reason.split(" (")[0] for p in fpfh)
        text += (f"; {_plural(len(fpfh), 'geometry-only (FPFH) alignment')} rejected: "
                 + ", ".join(f"{r} ({c})" for r, c in reasons.most_common()))
    return text


def _pair_cause(reason: str) -> str:
    """The kind of failure a failed pair's reason records."""
    if "SIFT matches" in reason or "RANSAC inliers" in reason:
        return "overlap"
    if reason.startswith("colours disagree"):
        return "colours"
    if "confirms" in reason:
        return "appearance"
    if reason.startswith("ICP fitness") or "saw as empty" in reason:
        return "alignment"
    return "other"


def lost_view_causes(views: list[View], lost: list[int], problems: list[str], cloud_points: list[int],
                     features: list[int], pairs: list[PairReport], min_points: int, min_features: int,
                     min_inliers: int) -> list[str]:
    """The measured causes of the ``lost`` views, grouped, largest group first ("199 views had ...")."""
    groups: dict[str, list[int]] = {}
    for k in lost:
        if problems[k].startswith("has impossible"):
            kind = "intrinsics"
        elif problems[k]:
            kind = "points"
        elif features[k] < min_features:
            kind = "features"
        else:   # the majority reason of its failed pairs, but for those failed by the other view's own problem
            failed = [p for p in pairs if p.failed and k in (p.i, p.j) and not problems[p.j if p.i == k else p.i]]
            # the levelled wide-baseline search is the last resort: its failures name the cause only alone
            failed = [p for p in failed if not p.method.startswith("levelled")] or failed
            kinds = Counter("levelled" if p.method.startswith("levelled") else _pair_cause(p.reason) for p in failed)
            kind = kinds.most_common(1)[0][0] if kinds else "apart"
        groups.setdefault(kind, []).append(k)

    out = []
    for kind, ks in sorted(groups.items(), key=lambda kv: -len(kv[1])):
        head = f"{_plural(len(ks), 'view')} had"
        failed = [p for p in pairs if p.failed and (p.i in ks or p.j in ks)]
        if kind == "intrinsics":
            out.append(f"{head} impossible camera intrinsics (view {_name(views, ks[0])}: "
                       f"{problems[ks[0]].split(': ', 1)[1]})")
        elif kind == "points":
            readings = _median([int(np.count_nonzero(views[k].depth > 0)) for k in ks])
            sizes = {views[k].shape for k in ks}
            size = f" in images of {sizes.pop()[1]}x{views[ks[0]].shape[0]} pixels" if len(sizes) == 1 else ""
            out.append(f"{head} too few valid depth points (median {_median([cloud_points[k] for k in ks]):.0f} "
                       f"in the registration cloud, at least {min_points} needed; median {readings:.0f} depth "
                       f"readings{size})")
        elif kind == "features":
            out.append(f"{head} too few SIFT features with depth (median {_median([features[k] for k in ks]):.0f}, "
                       f"at least {min_features} needed for {min_inliers} RANSAC inliers)")
        elif kind == "overlap":
            tried = [p for p in failed if _pair_cause(p.reason) == "overlap"]
            out.append(f"{head} too little overlap with the other views ({pair_statistics(tried, min_inliers)})")
        elif kind == "colours":
            out.append(f"{head} colours that disagree with the views they align to (views of another scene?)")
        elif kind == "appearance":
            out.append(f"{head} only geometry-only (FPFH) alignments that no SIFT match confirms "
                       "(views of another scene?)")
        elif kind == "levelled":
            tried = [p for p in failed if p.method.startswith("levelled")]
            reasons = Counter(p.reason.split(" (")[0].split(":")[0] for p in tried)
            out.append(f"{head} no level wide-baseline alignment (both views on their support plane, every turn "
                       "searched) that each view's depth explains: "
                       + ", ".join(f"{r} ({c})" for r, c in reasons.most_common())
                       + " (a view of another scene, or too little of the table seen in common?)")
        elif kind == "alignment":
            out.append(f"{head} alignments that failed the ICP fitness or free-space check")
        elif kind == "apart":
            out.append(f"{head} no registered link to the kept views (a separate group or no registrable "
                       "neighbour: another scene, or a gap in the capture)")
        else:
            out.append(f"{head} failed pairs: {failed[0].reason if failed else 'no pair attempted'}")
    return out


def view_cause(views: list[View], k: int, evidence: ViewEvidence | None, pairs: list[PairReport],
               min_inliers: int, checked: bool = False) -> str:
    """The measured cause of one lost view, as a clause for its warning ("" when nothing was measured).

    Registration failures: the cause ``lost_view_causes`` finds for the view alone (too few features,
    too little overlap, ...). A view the per-view check left out (``checked``) had registered pairs: what it
    brought is given, a few SIFT features or few depth readings being the likely reasons.
    """
    if evidence is None:
        return ""
    e = evidence
    if checked:
        depth = float(np.mean(views[k].depth > 0))
        few = []
        if e.n_features[k] < 2 * e.min_features:
            few.append(f"few SIFT features with depth ({e.n_features[k]}, {e.min_features} needed)")
        if depth < 0.5:
            few.append(f"depth missing over {1 - depth:.0%} of the image")
        return (f" (it has {'; '.join(few)})" if few else
                f" (it has {e.n_features[k]} SIFT features with depth and depth over {depth:.0%} of the image)")
    cause = lost_view_causes(views, [k], e.problems, e.cloud_points, e.n_features, pairs, e.min_view_points,
                             e.min_features, min_inliers)
    return f": it had {cause[0].split(' had ', 1)[1]}" if cause and " had " in cause[0] else ""


def loss_summary(views: list[View], kept: list[int], alone: bool, causes: list[str]) -> str:
    """The first warning of a registration that kept less than half its views.

    ``alone``: the one kept view registered to no other (it is only the reference frame); the causes count it.
    """
    where = f" (view {_name(views, kept[0])} alone, registered to no other)" if alone else ""
    return f"kept {len(kept)} of {len(views)} views{where}: " + "; ".join(causes)


def unrelated_error(views: list[View], related: list[int], pairs: list[PairReport],
                    min_inliers: int) -> RegistrationError:
    """The error for views that share no verified content: unrelated captures, to be processed one by one."""
    tried = [p for p in pairs if p.i in related and p.j in related]
    names = ", ".join(_name(views, k) for k in related[:6]) + (", ..." if len(related) > 6 else "")
    measured = f" ({pair_statistics(tried, min_inliers)})" if tried else ""
    return RegistrationError(
        f"no two of the {len(views)} views could be registered to each other: views {names} share no content "
        f"registration can verify{measured}. They seem to be unrelated captures (or views too far apart to "
        "overlap), not one scene seen from several sides; to process them one by one, run "
        "`supportmap run DIR --each`")


def registration_warnings(views: list[View], circular: bool, pairs: list[PairReport],
                          graph_poses: list[np.ndarray | None], poses: list[np.ndarray | None], *,
                          evidence: ViewEvidence | None, min_inliers: int, wide_angle_deg: float,
                          focal: list[tuple[str, float, int, int]] = (),
                          colmap_notes: list[str] = (), left_out: dict[int, str] | None = None) -> list[str]:
    """Every user-facing warning of a registration, from what it measured, in the order a reader needs them.

    ``graph_poses``: the pose graph's poses, before COLMAP filled any gap; ``poses``: the final ones;
    ``evidence``: the views' (None for the colmap backend, which has no pairs); ``focal``:
    ``consistency.focal_scale_findings``; ``colmap_notes``: what ``colmap.colmap_fill`` added; ``left_out``:
    the views the per-view check left out, with its reason. Every view left out is named with its measured
    cause (``view_cause``). A registration that keeps less than half its views says so, with the measured
    cause, first.
    """
    left_out = left_out or {}
    n = len(views)
    out: list[str] = []
    if evidence is not None:
        # "too far apart" is judged on the pairs of views with the depth and features to register: near-identical
        # views without them fail as well, for another reason
        judged = set(evidence.judged)
        adjacent = [p for p in pairs if (p.j == p.i + 1 or (circular and (p.i, p.j) == (n - 1, 0)))
                    and p.i in judged and p.j in judged]
        # one vote per neighbour pair: lost when no method registered it (SIFT, levelled or FPFH)
        registered = {(p.i, p.j) for p in adjacent if not p.failed}
        adjacent = [p for p in adjacent if not p.failed or (p.i, p.j) not in registered]
        adjacent = list({(p.i, p.j): p for p in adjacent}.values())
        lost_adjacent = sum(p.failed for p in adjacent)
        sparse = lost_adjacent * 2 >= len(adjacent) >= 3
        if any(r is None for r in graph_poses) and sparse:
            # most neighbours fail: a capture too sparse, not a foreign view (measured: 4 views 90 degrees apart)
            step = f"; {n} views around a pile are about {360 // n} degrees apart" if circular else ""
            out.append(f"{lost_adjacent} of {len(adjacent)} neighbouring view pairs could not be registered: "
                       "the views are probably too far apart (SIFT matching needs less than about 45 degrees "
                       f"between neighbours{step}); capture more views")
        for p in (p for p in adjacent if not p.failed):
            deg = float(rotation_angle_deg(p.transform[:3, :3]))
            if deg > wide_angle_deg:
                out.append(f"views {_name(views, p.i)} and {_name(views, p.j)} are {deg:.0f} degrees "
                           "apart: registration of views more than about 45 degrees apart is unreliable "
                           "(measured: 1-5 cm errors at 70-115 degrees); capture more views")
        for k in range(n):
            if sparse:
                break
            disagree = any(p.reason.startswith("colours disagree") for p in pairs if k in (p.i, p.j))
            if graph_poses[k] is None and disagree:
                out.append(f"view {_name(views, k)} does not match the views it aligns to (their colours "
                           "disagree): a view of another scene? It is left out")
    for name, scale, best, at_one in focal:
        out.append(f"camera intrinsics look wrong: registration residuals are lowest with {name} x {scale:.2f} "
                   f"({best} RANSAC inliers against {at_one} with the given {name}); check camera.json")
    out += colmap_notes
    for p in pairs:
        if p.failed:
            out.append(f"pair {_name(views, p.i)} -> {_name(views, p.j)} failed: {p.reason}")
    failed = [k for k in range(n) if poses[k] is None]
    for k in failed:
        if evidence is not None and evidence.problems[k]:
            msg = f"view {_name(views, k)} {evidence.problems[k]}; it is left out of the map"
        elif k in left_out:
            msg = (f"view {_name(views, k)} is left out of the map by the per-view check after the global "
                   f"refinement: {left_out[k]}{view_cause(views, k, evidence, pairs, min_inliers, checked=True)}")
        else:
            msg = (f"view {_name(views, k)} could not be registered and is left out of the map"
                   f"{view_cause(views, k, evidence, pairs, min_inliers)}")
        out.append(msg)
        log.warning(msg)
    kept = [k for k in range(n) if poses[k] is not None]
    if 2 * len(kept) < n:
        if evidence is None:
            causes = [f"{len(failed)} views were not registered by pycolmap structure-from-motion (too few verified "
                      "feature matches with the registered views)"]
            alone = False
        else:
            alone = len(kept) == 1 and not any(not p.failed for p in pairs)
            e = evidence
            causes = lost_view_causes(views, failed + (kept if alone else []), e.problems, e.cloud_points,
                                      e.n_features, pairs, e.min_view_points, e.min_features, min_inliers)
        out.insert(0, loss_summary(views, kept, alone, causes))
        log.warning(out[0])
    return out
