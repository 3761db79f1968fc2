"""Projection of a global support order back to every view (thesis 4.5; FORMAT.md order.json per_view)."""

from __future__ import annotations

from collections.abc import Sequence

from supportmap.inference.order import SupportOrder
from supportmap.multiview.region_table import RegionTable


def project_order(order: SupportOrder, table: RegionTable,
                  visible: Sequence[set[int]] | None = None) -> list[dict]:
    """Per-view steps of ``order``: global id, local id (0 if absent) and whether the view shows it.

    ``visible`` optionally gives, per view, the global ids actually shown (e.g. after dropping
    tiny regions); by default a region is visible in a view when T_R has a local id for it.
    A step with ``visible: false`` is an object that view hides but that must still be removed.
    """
    out = []
    for view in range(table.n_views):
        steps = []
        for gid in order.order:
            local = table.local_of(view, int(gid))
            shown = local != 0 if visible is None else int(gid) in visible[view]
            steps.append({"region": int(gid), "local": int(local), "visible": bool(shown)})
        out.append({"view": view, "steps": steps})
    return out


def hidden_in_view(projected: list[dict], view: int) -> list[int]:
    """Global ids a view's projected order lists as hidden (``visible: false``)."""
    for entry in projected:
        if entry["view"] == view:
            return [s["region"] for s in entry["steps"] if not s["visible"]]
    return []
