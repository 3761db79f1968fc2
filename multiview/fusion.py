"""Global support matrix (thesis 4.4.2): per-view relations merged with frequency f_o, conflicts resolved.

Input relations are already in global region ids. Each view counts a relation
once; f_o is the number of views that infer it. With registered views the number
of views that show both regions is known too (co-visibility): a pair inferred in
fewer than ``min_share`` of the views that show both is dropped first (a relation
one view in ten hallucinates is noise; the thesis keeps every f_o >= 1, i.e. 0), and so is a pair
that fewer than ``min_views`` views show together (with segmented regions, nearly all of them are a
fragment that one view cut off an object, related to whatever it touches in that view).
Conflicts, in the thesis' order:

1. one pair with different types -> the type of highest f_o; ties side > below > containment;
2. one region with rival supporters of one type -> highest f_o, except that supporters
   whose f_o is within ``margin`` of the best are partial support and are all kept; with
   co-visibility, a rival inferred by more than ``keep_share`` of the views showing both regions
   is kept as partial support too (an object resting on the table and on another object is seen
   on the smaller supporter only from the views that see that contact);
3. loops (R by S and S by R, or longer cycles) -> the weakest relation on a cycle is
   dropped (lowest f_o, then side < below < containment, then ids) until none is left.

Every resolution is logged (rule, kept, dropped, reason) for support.json. The
result does not depend on the order in which views or relations arrive.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field

from supportmap.datasets.errors import ConfigError
from supportmap.datasets.types import SupportRelation, SupportType
from supportmap.inference.order import TYPE_PREFERENCE, break_cycles

log = logging.getLogger(__name__)


@dataclass(frozen=True, order=True)
class FusedRelation:
    """One relation of the global support matrix with its frequency of occurrence f_o."""

    supported: int
    supporter: int
    type: SupportType
    frequency: int
    partial: bool = False

    @property
    def relation(self) -> SupportRelation:
        """The plain [R, S, T] relation."""
        return SupportRelation(self.supported, self.supporter, self.type)

    def as_dict(self) -> dict:
        """support.json "global" entry."""
        return {"supported": int(self.supported), "supporter": int(self.supporter), "type": self.type.label,
                "frequency": int(self.frequency), "partial": bool(self.partial)}


@dataclass
class FusedSupport:
    """The fused, acyclic global support graph and the log of every conflict resolution."""

    relations: list[FusedRelation] = field(default_factory=list)
    log: list[dict] = field(default_factory=list)
    n_views: int = 0

    @property
    def support(self) -> list[SupportRelation]:
        """The kept relations as plain SupportRelations."""
        return [r.relation for r in self.relations]

    @property
    def weights(self) -> dict[SupportRelation, int]:
        """f_o of every kept relation (for ``support_order(..., weights=...)``)."""
        return {r.relation: r.frequency for r in self.relations}

    def as_dict(self) -> dict:
        """JSON-ready form: global relations and the resolution log."""
        return {"global": [r.as_dict() for r in self.relations], "resolutions": self.log}


def _entry(rule: str, kept: Iterable[SupportRelation], dropped: Iterable[SupportRelation], reason: str) -> dict:
    return {"rule": rule, "kept": [r.as_triplet() for r in sorted(kept)],
            "dropped": [r.as_triplet() for r in sorted(dropped)], "reason": reason}


def count_frequencies(per_view: Iterable[Iterable[SupportRelation]],
                      known_ids: set[int] | None = None) -> tuple[Counter, list[dict]]:
    """f_o of each relation (views that infer it, each view counted once); self-loops and unknown ids dropped."""
    freq: Counter = Counter()
    dropped: dict[str, set[SupportRelation]] = {"self_loop": set(), "unknown_id": set()}
    for rels in per_view:
        for rel in set(rels):
            if rel.supported == rel.supporter:
                dropped["self_loop"].add(rel)
            elif known_ids is not None and not {rel.supported, rel.supporter} <= known_ids:
                dropped["unknown_id"].add(rel)
            else:
                freq[rel] += 1
    reasons = {"self_loop": "a region cannot support itself",
               "unknown_id": "a region id that is not in the region-mapping table"}
    entries = [_entry(rule, [], rels, reasons[rule]) for rule, rels in dropped.items() if rels]
    return freq, entries


def _resolve_types(freq: Counter) -> tuple[dict[tuple[int, int], SupportRelation], list[dict]]:
    """Rule 1: one type per (supported, supporter) pair, by f_o then side > below > containment."""
    by_pair: dict[tuple[int, int], list[SupportRelation]] = {}
    for rel in sorted(freq):
        by_pair.setdefault((rel.supported, rel.supporter), []).append(rel)
    chosen, entries = {}, []
    for pair, rels in sorted(by_pair.items()):
        best = max(rels, key=lambda r: (freq[r], TYPE_PREFERENCE[r.type]))
        chosen[pair] = best
        if len(rels) > 1:
            tie = sum(freq[r] == freq[best] for r in rels) > 1
            why = (f"same pair inferred as {', '.join(f'{r.type.label} (f_o={freq[r]})' for r in rels)}; "
                   + ("tie broken side > below > containment" if tie else "highest f_o kept"))
            entries.append(_entry("type_conflict", [best], [r for r in rels if r != best], why))
    return chosen, entries


def _resolve_rivals(chosen: dict[tuple[int, int], SupportRelation], freq: Counter, margin: float,
                    share: dict[tuple[int, int], float] | None = None,
                    keep_share: float = 1.0) -> tuple[dict[SupportRelation, bool], list[dict]]:
    """Rule 2: rival supporters of one type -> highest f_o; near-equal ones, and ones inferred by
    more than ``keep_share`` of the views showing the pair (``share``), kept as partial support."""
    share = share or {}
    groups: dict[tuple[int, SupportType], list[SupportRelation]] = {}
    for rel in chosen.values():
        groups.setdefault((rel.supported, rel.type), []).append(rel)
    kept, entries = {}, []
    for (region, stype), rels in sorted(groups.items()):
        if len(rels) == 1:
            kept[rels[0]] = False
            continue
        top = max(freq[r] for r in rels)
        near = [r for r in rels if freq[r] >= (1.0 - margin) * top  # margin: thesis "nearly equal"
                or (freq[r] >= 2 and share.get((r.supported, r.supporter), 0.0) > keep_share)]
        far = [r for r in rels if r not in near]
        for r in near:
            kept[r] = len(near) > 1
        desc = ", ".join(f"{r.supporter} (f_o={freq[r]})" for r in sorted(rels, key=lambda r: (-freq[r], r)))
        if far:
            entries.append(_entry("rival_supporters", near, far,
                                  f"region {region} supported from {stype.label} by {desc}; highest f_o kept"
                                  + (", near-equal or reliably seen ones as partial support" if len(near) > 1 else "")))
        else:
            entries.append(_entry("partial_support", near, [],
                                  f"region {region} supported from {stype.label} by {desc}; frequencies "
                                  f"within {margin:.0%} of each other or each inferred by at least "
                                  f"{keep_share:.0%} of the views showing it: all kept as partial support"))
    return kept, entries


def covisibility(visible: Iterable[Iterable[int]]) -> Counter:
    """Number of views showing both regions of each unordered pair (``frozenset``) of global ids."""
    cov: Counter = Counter()
    for ids in visible:
        ids = sorted(set(int(i) for i in ids))
        cov.update(frozenset((a, b)) for k, a in enumerate(ids) for b in ids[k + 1:])
    return cov


def _pair_counts(freq: Counter, visible: list[set[int]]) -> dict[tuple[int, int], tuple[int, int]]:
    """Per (supported, supporter) pair: (views inferring it, any type; views showing both regions)."""
    cov = covisibility(visible)
    pair_f: Counter = Counter()
    for rel, f in freq.items():
        pair_f[(rel.supported, rel.supporter)] += f
    # a view that infers the pair shows both
    return {(a, b): (f, max(cov[frozenset((a, b))], f)) for (a, b), f in pair_f.items()}


def pair_shares(freq: Counter, visible: list[set[int]]) -> dict[tuple[int, int], float]:
    """Per (supported, supporter) pair: the share of the views showing both regions that infer it (any type)."""
    return {pair: f / n for pair, (f, n) in _pair_counts(freq, visible).items()}


def _drop_rare(freq: Counter, visible: list[set[int]], min_share: float, side_factor: float = 1.0) -> list[dict]:
    """Remove pairs inferred (any type) in fewer than ``min_share`` of the views showing both regions
    (``side_factor * min_share`` for pairs some view infers as side support)."""
    by_pair: dict[tuple[int, int], list[SupportRelation]] = {}
    for r in freq:
        by_pair.setdefault((r.supported, r.supporter), []).append(r)
    entries = []
    for (a, b), (f, n) in sorted(_pair_counts(freq, visible).items()):
        rels = by_pair[(a, b)]
        side = f >= 2 and any(r.type == SupportType.SIDE for r in rels)  # one view alone is never enough
        share = min_share * (side_factor if side else 1.0)
        if f < share * n:
            for r in rels:
                del freq[r]
            entries.append(_entry("rare", [], rels, f"region {a} on {b} inferred in {f} of the {n} views "
                                  f"showing both (< {share:.0%})"))
    return entries


def _drop_unseen(freq: Counter, visible: list[set[int]], min_views: int) -> list[dict]:
    """Remove pairs (any type) that fewer than ``min_views`` views show together."""
    by_pair: dict[tuple[int, int], list[SupportRelation]] = {}
    for r in freq:
        by_pair.setdefault((r.supported, r.supporter), []).append(r)
    entries = []
    for (a, b), (f, n) in sorted(_pair_counts(freq, visible).items()):
        if n < min_views:
            rels = by_pair[(a, b)]
            for r in rels:
                del freq[r]
            entries.append(_entry("few_views", [], rels, f"region {a} on {b}: only {n} view(s) show both "
                                  f"(< {min_views})"))
    return entries


def fuse_support(per_view: list[list[SupportRelation]], margin: float = 0.2,
                 known_ids: set[int] | None = None, visible: list[set[int]] | None = None,
                 min_share: float = 0.2, keep_share: float = 0.35, side_factor: float = 0.5,
                 min_views: int = 2) -> FusedSupport:
    """Merge per-view relations (global ids) into one acyclic global support graph (thesis 4.4.2).

    ``visible``: per view, the global ids it shows (same order as ``per_view``); with it,
    pairs inferred in fewer than ``min_share`` of the views showing both are dropped, and rival
    supporters inferred by more than ``keep_share`` of those views are all kept (partial support;
    0.35 measured on 20 generated 10-view circular scenes: every such rival was a true supporter).
    Side support is seen only by the views that look along the contact (the gap between a leaning
    object and its supporter shows in profile only), so pairs inferred as side support need only
    ``side_factor`` times ``min_share`` when two or more views infer them (0.5: two views in twenty at
    the default 0.2; a pair one view alone infers is noise as often as not with segmented regions).
    With ``visible``, a pair that fewer than ``min_views`` views show together is dropped too (never
    more than the number of views, so one view alone keeps its relations; 1 = thesis: keep all).
    The defaults are the measured ones of FusionConfig (supportmap/config.py), where each is sourced;
    the thesis' own rule is ``min_share=0.0, min_views=1``.
    """
    if not 0.0 <= margin < 1.0:
        raise ConfigError(f"partial-support margin must be in [0, 1), got {margin}")
    if not 0.0 <= min_share <= 1.0:
        raise ConfigError(f"co-visibility share must be in [0, 1], got {min_share}")
    if not 0.0 <= side_factor <= 1.0:
        raise ConfigError(f"side-support share factor must be in [0, 1], got {side_factor}")
    if not 0.0 <= keep_share <= 1.0:
        raise ConfigError(f"rival keep share must be in [0, 1], got {keep_share}")
    if min_views < 1:
        raise ConfigError(f"co-visible views of a fused pair must be >= 1, got {min_views}")
    if visible is not None and len(visible) != len(per_view):
        raise ConfigError(f"{len(per_view)} views of relations but {len(visible)} visibility sets")
    freq, entries = count_frequencies(per_view, known_ids)
    if visible is not None and min(min_views, len(per_view)) > 1:
        entries += _drop_unseen(freq, [set(v) for v in visible], min(min_views, len(per_view)))
    if visible is not None and min_share > 0:
        entries += _drop_rare(freq, [set(v) for v in visible], min_share, side_factor)
    shares = pair_shares(freq, [set(v) for v in visible]) if visible is not None else None
    chosen, more = _resolve_types(freq)
    entries += more
    partial, more = _resolve_rivals(chosen, freq, margin, shares, keep_share)
    entries += more
    kept, broken = break_cycles(list(partial), weights=freq)
    for rel in broken:
        entries.append(_entry("loop", [], [rel],
                              f"relation closes a support loop; weakest on the loop (f_o={freq[rel]}, "
                              f"{rel.type.label}) dropped"))
    fused = sorted(FusedRelation(r.supported, r.supporter, r.type, freq[r], partial[r]) for r in kept)
    for e in entries:
        log.debug("fusion %s: kept %s dropped %s (%s)", e["rule"], e["kept"], e["dropped"], e["reason"])
    return FusedSupport(relations=fused, log=entries, n_views=len(per_view))
