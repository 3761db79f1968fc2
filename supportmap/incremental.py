"""Incremental registration: a grown sequence registers only its new views (docs/stages.md, "Incremental runs").

``supportmap run SEQ --out OUT --resume`` after SEQ gained views, and ``supportmap watch``, reach
``resume_registration`` from the pipeline's registration stage. The cached registration of a run holds,
beside the poses, the content digest of every view it registered and a digest of the registration
settings. When no entry matches the whole selection but one matches a subset of it (same settings,
every one of its views still there), that entry's poses are kept as they are and only the new views
are registered: each against its registered neighbours by index (wrapping round in a circular capture),
and when those all fail, against every registered view. Its pose is the pair transform composed with
the fixed pose of the partner, averaged over the partners that agree with the best pair (rotations by
their chordal mean, translations by the inlier-weighted mean). Every ``pipeline.full_optimise_every``
views added since the last full registration the whole sequence is registered again from scratch
(pairs, pose graph, gravity), which keeps drift out. A new view no pair registers is left out and named
in a warning.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from pathlib import Path

import numpy as np

from supportmap.datasets.types import View

log = logging.getLogger(__name__)

__all__ = ["settings_digest", "view_digests", "registration_key", "resume_registration", "partner_order",
           "average_poses", "AGREE_M", "AGREE_DEG"]

# a new view's pose candidates (one per registered partner) are averaged when they lie this close to the best
AGREE_M = 0.02
AGREE_DEG = 2.0
NEIGHBOURS = 2   # partners by index on each side of a new view
# views whose registration data (clouds, features) stay in memory between runs of one process (``watch``):
# a new view's partners are then prepared once; ~1 MB each at 640x480
PREPARED_VIEWS = 32
_PREPARED: dict[tuple[str, str], tuple] = {}


def settings_digest(settings) -> str:
    """sha256 over what shapes the poses: the backend, the keywords (not the thread count), a camera-pose file's
    content. ``circular`` is not in it: a capture that grew may not be a closed circle any more."""
    keywords = {k: v for k, v in settings.keywords.items() if k != "workers"}
    h = hashlib.sha256(json.dumps({"reg": {"backend": settings.backend, **keywords}}, sort_keys=True,
                                  default=str).encode())
    pose_file = keywords.get("camera_pose")
    if pose_file and Path(pose_file).is_file():
        h.update(Path(pose_file).read_bytes())
    return h.hexdigest()[:32]


def view_digests(views: list[View]) -> list[str]:
    """Each view's content digest (colour and depth; labels and given poses never reach registration)."""
    from supportmap.pipeline import content_hash

    return [content_hash(dataclasses.replace(v, labels=None, pose=None), 0, {}) for v in views]


def registration_key(digests: list[str], circular: bool, settings) -> str:
    """The registration stage's cache key from the views' digests (``pipeline._registration_key``'s value)."""
    keywords = {k: v for k, v in settings.keywords.items() if k != "workers"}
    h = hashlib.sha256(json.dumps({"reg": {"backend": settings.backend, **keywords}, "circular": circular},
                                  sort_keys=True, default=str).encode())
    pose_file = keywords.get("camera_pose")
    if pose_file and Path(pose_file).is_file():
        h.update(Path(pose_file).read_bytes())
    for d in digests:
        h.update(d.encode())
    return "reg-" + h.hexdigest()[:32]


def partner_order(k: int, registered: list[int], n: int, circular: bool) -> list[list[int]]:
    """The registered views a new view ``k`` is tried against, in rounds: its nearest registered neighbour on
    each side by index (the capture order, wrapping round when ``circular``), then the next ``NEIGHBOURS - 1``
    on each side, then every other registered view. A round is tried only while fewer than two pairs agree."""
    reg = set(registered)
    sides: list[list[int]] = [[], []]
    for side, step in enumerate((-1, 1)):
        j = k
        for _ in range(n):
            j += step
            if circular:
                j %= n
            if not 0 <= j < n or j == k:
                break
            if j in reg and j not in sides[0] + sides[1]:
                sides[side].append(j)
            if len(sides[side]) >= NEIGHBOURS:
                break
    first = [s[0] for s in sides if s]
    second = [j for s in sides for j in s[1:]]
    rest = [j for j in registered if j not in first and j not in second]
    return [r for r in (first, second, rest) if r]


def _chordal_mean(rotations: list[np.ndarray], weights: list[float]) -> np.ndarray:
    """The rotation nearest (Frobenius) to the weighted sum of ``rotations``."""
    m = sum(w * r for r, w in zip(rotations, weights))
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def average_poses(candidates: list[np.ndarray], weights: list[float]) -> tuple[np.ndarray, list[int]]:
    """The pose of the candidates that agree with the heaviest one (within AGREE_M / AGREE_DEG), and which."""
    from supportmap.registration.metrics import rotation_angle_deg

    best = int(np.argmax(weights))
    ref = candidates[best]
    used = [k for k, c in enumerate(candidates)
            if np.linalg.norm(c[:3, 3] - ref[:3, 3]) <= AGREE_M
            and rotation_angle_deg(ref[:3, :3].T @ c[:3, :3]) <= AGREE_DEG]
    w = [float(weights[k]) for k in used]
    pose = np.eye(4)
    pose[:3, :3] = _chordal_mean([candidates[k][:3, :3] for k in used], w)
    pose[:3, 3] = sum(wk * candidates[k][:3, 3] for k, wk in zip(used, w)) / sum(w)
    return pose, used


def _find_base(cache, digests: list[str], settings_key: str):
    """The cached registration with these settings whose views are the largest proper subset of ``digests``."""
    wanted = set(digests)
    best = None
    for key, arrays, info in cache.entries("reg-", ("poses",), ("pairs", "warnings", "report")):
        keys = info.get("view_keys") or []
        if info.get("settings_key") != settings_key or not keys or len(set(keys)) != len(keys):
            continue
        if len(keys) != len(arrays["poses"]) or not set(keys) < wanted:
            continue
        if best is None or len(keys) > len(best[2]["view_keys"]):
            best = (key, arrays, info)
    return best


def resume_registration(cache, stage, views: list[View], circular: bool, full_optimise_every: int = 5):
    """A ``Registered`` for ``views`` from a cached registration of a subset of them, or None (register all).

    ``stage``: the pipeline's registration stage (its settings, and how its output is saved).
    None when the cache holds the whole selection already (the stage's own hit), holds no usable subset,
    or ``full_optimise_every`` views have been added since the last full registration (counting these). The result
    is stored under the whole selection's key, so the next run of the same views is a plain hit.
    """
    from supportmap.pipeline import Registered

    settings = stage.settings
    if stage.saved is None or cache.root is None or not cache.read or settings.use_given_poses or settings.backend == "colmap":
        return None
    t0 = time.perf_counter()
    digests = view_digests(views)
    key = registration_key(digests, circular, settings)
    if (cache.root / f"{key}.json").is_file():
        return None
    skey = settings_digest(settings)
    found = _find_base(cache, digests, skey)
    if found is None:
        return None
    base_key, arrays, info = found
    index = {d: k for k, d in enumerate(info["view_keys"])}
    new = [k for k, d in enumerate(digests) if d not in index]
    since = int(info.get("since_full", 0)) + len(new)
    if since >= full_optimise_every:
        log.info("%d view(s) added since the last full registration: registering all %d views again",
                 since, len(views))
        return None
    old_poses = [None if np.isnan(p).any() else p for p in arrays["poses"]]
    poses: list[np.ndarray | None] = [None] * len(views)
    for k, d in enumerate(digests):
        if d in index:
            poses[k] = old_poses[index[d]]
    tried, warnings = _register_new(views, digests, poses, new, circular, settings)
    name = [v.name or f"{k:06d}" for k, v in enumerate(views)]
    report = dict(info["report"])
    old_of = {index[d]: k for k, d in enumerate(digests) if d in index}
    report["pairs"] = [dict(p, i=old_of.get(p["i"], p["i"]), j=old_of.get(p["j"], p["j"]))
                       for p in report.get("pairs", [])] + tried
    report["failed_views"] = sorted(k for k, p in enumerate(poses) if p is None)
    report["warnings"] = list(info["warnings"]) + warnings
    report["incremental"] = {"base": base_key, "kept": len(index), "added": [name[k] for k in new],
                             "registered": [name[k] for k in new if poses[k] is not None],
                             "pairs": [[name[p["i"]], name[p["j"]]] for p in tried],
                             "since_full": since, "seconds": round(time.perf_counter() - t0, 4)}
    named = []
    for p in tried:
        d = dict(p)
        d.pop("transform", None)
        d["i"], d["j"] = name[p["i"]], name[p["j"]]
        named.append(d)
    out = Registered(poses, list(info["pairs"]) + named, list(info["warnings"]) + warnings, report,
                     view_keys=digests, settings_key=skey, since_full=since)
    cache.store(key, *stage.saved.save(out))
    return out


def _register_new(views: list[View], digests: list[str], poses: list, new: list[int], circular: bool, settings):
    """Register each new view against the fixed poses (``poses`` filled in place): pair reports and warnings."""
    from supportmap.registration.prepare import prepare_views, register_view_pair
    from supportmap.registration.settings import RegistrationSettings, pair_keywords
    from supportmap.registration.threads import parallel_map

    s = RegistrationSettings.from_keywords(backend=settings.backend, **settings.keywords).for_views(views)
    keywords = pair_keywords(s)
    n = len(views)
    skey = settings_digest(settings)

    def prepare(ks: list[int]) -> None:
        todo = [k for k in ks if (skey, digests[k]) not in _PREPARED]
        if todo:
            pv = prepare_views([views[k] for k in todo], s)
            for local, k in enumerate(todo):
                _PREPARED[(skey, digests[k])] = (pv, local)
                while len(_PREPARED) > PREPARED_VIEWS:
                    _PREPARED.pop(next(iter(_PREPARED)))
        for k in ks:
            _PREPARED[(skey, digests[k])] = _PREPARED.pop((skey, digests[k]))   # most recently used last
            prepared_of[k] = _PREPARED[(skey, digests[k])]

    prepared_of: dict[int, tuple] = {}

    def pair(a: int, b: int):
        """Register views a (registered) and b (new): the pose of b in a's frame."""
        pa, la = prepared_of[a]
        pb, lb = prepared_of[b]
        two = _two_prepared(pa, la, pb, lb)
        p = register_view_pair([views[a], views[b]], two, 0, 1, keywords)
        p.i, p.j = a, b
        return p

    tried, warnings = [], []
    for k in new:
        registered = [j for j in range(n) if poses[j] is not None]
        if not registered:
            break
        reports = []
        for partners in partner_order(k, registered, n, circular):
            prepare(partners + [k])
            reports += parallel_map(lambda j: pair(j, k), partners, s.workers)
            if sum(not p.failed for p in reports) >= 2:
                break
        tried += [p.as_json() for p in reports]
        good = [p for p in reports if not p.failed]
        if not good:
            why = "; ".join(f"{views[p.i].name or p.i}: {p.reason or 'failed'}" for p in reports[:4])
            msg = (f"view {views[k].name or k} could not be registered against the {len(registered)} registered "
                   f"views (pairs tried: {len(reports)}{'; ' + why if why else ''}); left out")
            log.warning(msg)
            warnings.append(msg)
            continue
        candidates = [poses[p.i] @ p.transform for p in good]
        poses[k], _ = average_poses(candidates, [max(p.inliers, 1) * max(p.fitness, 1e-3) for p in good])
    return tried, warnings


def _two_prepared(pa, la: int, pb, lb: int):
    """A PreparedViews of two views taken from two (possibly different) preparations."""
    from supportmap.registration.diagnosis import ViewEvidence
    from supportmap.registration.prepare import PreparedViews

    def pick(field: str):
        va, vb = getattr(pa, field), getattr(pb, field)
        return None if va is None or vb is None else [va[la], vb[lb]]

    ea, eb = pa.evidence, pb.evidence
    evidence = ViewEvidence([ea.problems[la], eb.problems[lb]], [ea.cloud_points[la], eb.cloud_points[lb]],
                            [ea.n_features[la], eb.n_features[lb]], [], ea.min_view_points, ea.min_features)
    return PreparedViews(pick("feats"), pick("clouds"), pick("sources"), pick("targets"), pick("surfaces"),
                         pick("photo_sources"), evidence)
