"""Multi-view pose graph over registered pairs, optimised with Open3D's global optimisation (line process).

Registration step 5 (``pose_graph_poses``): the largest connected set of views, extra edges between
other overlapping views, and the edge check that fails the one wrong edge bending the rest.
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np
import open3d as o3d

from supportmap.datasets.types import View
from supportmap.registration.metrics import rotation_angle_deg
from supportmap.registration.pairwise import PairReport, overlap_fraction, register_pair_from_poses
from supportmap.registration.threads import parallel_map

log = logging.getLogger(__name__)

reg = o3d.pipelines.registration


def connected_views(n: int, pairs: list[PairReport]) -> list[set[int]]:
    """Connected components of the views under the successful pairs, largest first (ties: lowest view)."""
    adj: dict[int, set[int]] = {k: set() for k in range(n)}
    for p in pairs:
        if not p.failed:
            adj[p.i].add(p.j)
            adj[p.j].add(p.i)
    seen: set[int] = set()
    comps = []
    for s in range(n):
        if s in seen:
            continue
        comp, queue = {s}, deque([s])
        while queue:
            a = queue.popleft()
            for b in adj[a] - comp:
                comp.add(b)
                queue.append(b)
        seen |= comp
        comps.append(comp)
    return sorted(comps, key=lambda c: (-len(c), min(c)))


def initial_poses(views: set[int], pairs: list[PairReport], reference: int) -> dict[int, np.ndarray]:
    """Poses from a breadth-first spanning tree of the pairs, preferring adjacent (odometry) pairs."""
    good = sorted((p for p in pairs if not p.failed and p.i in views and p.j in views),
                  key=lambda p: (abs(p.j - p.i) != 1, -p.fitness))
    poses = {reference: np.eye(4)}
    changed = True
    while changed:
        changed = False
        for p in good:
            if p.i in poses and p.j not in poses:
                poses[p.j] = poses[p.i] @ p.transform
                changed = True
            elif p.j in poses and p.i not in poses:
                poses[p.i] = poses[p.j] @ np.linalg.inv(p.transform)
                changed = True
    return poses


def optimise_pose_graph(views: set[int], pairs: list[PairReport], reference: int, voxel_size: float = 0.01,
                        edge_prune_threshold: float = 0.25, preference_loop_closure: float = 1.0,
                        max_iterations: int = 100) -> dict[int, np.ndarray]:
    """Camera-to-world poses (view ``reference`` = identity) of ``views`` after pose-graph optimisation.

    Adjacent pairs are certain (odometry) edges; every other pair (the loop closure
    last -> first and extra overlapping pairs) is an uncertain edge the line process may prune.
    """
    init = initial_poses(views, pairs, reference)
    order = sorted(init)
    node = {v: k for k, v in enumerate(order)}
    graph = reg.PoseGraph()
    for v in order:
        graph.nodes.append(reg.PoseGraphNode(init[v]))
    for p in pairs:
        if p.failed or p.i not in node or p.j not in node:
            continue
        # Open3D edge: transformation maps source (j) points into the target (i) frame
        graph.edges.append(reg.PoseGraphEdge(node[p.j], node[p.i], p.transform, p.information,
                                             uncertain=abs(p.j - p.i) != 1))
    if len(order) > 1:
        option = reg.GlobalOptimizationOption(max_correspondence_distance=1.5 * voxel_size,
                                              edge_prune_threshold=edge_prune_threshold,
                                              preference_loop_closure=preference_loop_closure,
                                              reference_node=node[reference])
        crit = reg.GlobalOptimizationConvergenceCriteria()
        crit.max_iteration = max_iterations
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(), crit, option)
    out = {v: np.asarray(graph.nodes[node[v]].pose).copy() for v in order}
    ref_inv = np.linalg.inv(out[reference])
    return {v: ref_inv @ p for v, p in out.items()}


def overlap_candidates(views: list[View], clouds: list, poses: dict[int, np.ndarray], done: set[tuple[int, int]],
                       per_view: int = 2, min_overlap: float = 0.3, max_angle_deg: float = 45.0,
                       sample: int = 300) -> list[tuple[int, int]]:
    """Non-adjacent view pairs whose clouds overlap by at least ``min_overlap`` under ``poses``, best first.

    Each view j gets at most ``per_view`` partners i < j - 1 whose optical axes are within
    ``max_angle_deg`` of its own (views from opposite sides see different faces of the pile).
    """
    cos_max = np.cos(np.radians(max_angle_deg))
    pts = {}
    for b in poses:
        p = np.asarray(clouds[b].points)
        pts[b] = p[:: max(1, len(p) // sample)]
    chosen = []
    for b in sorted(poses):
        scored = []
        for a in sorted(poses):
            if a >= b - 1 or (a, b) in done or (b, a) in done or poses[a][:3, 2] @ poses[b][:3, 2] < cos_max:
                continue
            rel = np.linalg.inv(poses[a]) @ poses[b]
            f = overlap_fraction(views[a], pts[b] @ rel[:3, :3].T + rel[:3, 3])
            if f >= min_overlap:
                scored.append((f, a))
        chosen += [(a, b) for f, a in sorted(scored, reverse=True)[:per_view]]
    return chosen


def edge_excess(p: PairReport, poses: dict[int, np.ndarray], max_edge_deg: float = 3.0,
                max_edge_m: float = 0.05) -> tuple[float, float, float]:
    """How far a pair's transform disagrees with ``poses``: (the larger of degrees / ``max_edge_deg`` and
    metres / ``max_edge_m``, degrees, metres); above 1 the edge disagrees."""
    d = np.linalg.inv(np.linalg.inv(poses[p.i]) @ poses[p.j]) @ p.transform
    deg, metres = float(rotation_angle_deg(d[:3, :3])), float(np.linalg.norm(d[:3, 3]))
    return max(deg / max_edge_deg, metres / max_edge_m), deg, metres


def reject_disagreeing_edges(n: int, pairs: list[PairReport], reference: int, poses: dict[int, np.ndarray],
                             voxel_size: float = 0.01, max_edge_deg: float = 3.0,
                             max_edge_m: float = 0.05) -> dict[int, np.ndarray]:
    """The optimised poses once no edge disagrees with them beyond ``max_edge_deg`` / ``max_edge_m``;
    the edges failed on the way are marked failed in ``pairs``, with the disagreement as reason.

    One wrong edge must not bend the rest: while an edge disagrees, each edge is judged against the
    graph optimised without it, and of those that disagree the one whose alignment is weakest (ICP
    fitness minus twice its free-space violation) is failed (a wrong alignment pulls the poses towards
    itself, so the largest residual need not be the wrong edge).
    """
    opt = poses
    for _ in range(len(pairs)):
        live = [p for p in pairs if not p.failed and p.i in opt and p.j in opt]
        if not any(edge_excess(p, opt, max_edge_deg, max_edge_m)[0] > 1.0 for p in live):
            break
        judged = []
        for p in live:
            p.failed = True
            rest = connected_views(n, pairs)
            held = next(c for c in rest if reference in c)
            if p.i in held and p.j in held:
                e = edge_excess(p, optimise_pose_graph(held, pairs, reference, voxel_size), max_edge_deg, max_edge_m)
                if e[0] > 1.0:
                    judged.append((p.fitness - 2 * p.violation, e, p))
            p.failed = False
        if not judged:
            break
        _, (_, deg, metres), worst = min(judged, key=lambda x: x[0])
        worst.failed = True
        worst.reason = f"disagrees with the other pairs by {deg:.1f} degrees / {100 * metres:.1f} cm"
        log.debug("pair %d-%d failed: %s", worst.i, worst.j, worst.reason)
        main = next(c for c in connected_views(n, pairs) if reference in c)
        opt = optimise_pose_graph(main, pairs, reference, voxel_size) if len(main) > 1 else {reference: np.eye(4)}
    return opt


def pose_graph_poses(views: list[View], pairs: list[PairReport], clouds: list, sources: list, *,
                     voxel_size: float = 0.01, min_fitness: float = 0.2, colored_icp: bool = False,
                     max_violation: float = 0.15, icp_stages: tuple[float, ...] = (4.0, 1.5),
                     icp_backend: str = "open3d", overlap_edges: int = 2, min_overlap: float = 0.3,
                     workers: int = 1, overlap_iterations: int = 20, targets: list | None = None,
                     icp_tolerance: tuple[float, float] = (1e-6, 1e-6), skip: set[int] | None = None,
                     max_edge_deg: float = 3.0, max_edge_m: float = 0.05
                     ) -> tuple[list[np.ndarray | None], list[PairReport]]:
    """Raw poses of the largest connected set of views (others None), and ``pairs`` with the extra overlap edges.

    The graph is optimised, extra edges between other overlapping views are registered from the optimised
    poses (``overlap_edges`` per view, ``overlap_iterations`` of ICP's finest stage) and the graph optimised
    again; then ``reject_disagreeing_edges``. ``skip``: views that cannot be registered (no depth); a set of
    them alone is never the main one while another set exists.
    """
    n = len(views)
    pairs = list(pairs)
    comps = connected_views(n, pairs)
    main = next((c for c in comps if not c <= (skip or set())), comps[0])
    raw: list[np.ndarray | None] = [None] * n
    if len(main) == 1 and n > 1:
        raw[min(main)] = np.eye(4)
        return raw, pairs
    ref = min(main)
    opt = optimise_pose_graph(main, pairs, ref, voxel_size)
    if overlap_edges > 0 and len(main) > 2:
        # extra edges between other overlapping views, started from the optimised poses
        todo = overlap_candidates(views, sources, opt, {(p.i, p.j) for p in pairs}, overlap_edges, min_overlap)
        extra = parallel_map(lambda ab: register_pair_from_poses(
            ab[0], ab[1], clouds[ab[0]], sources[ab[1]], np.linalg.inv(opt[ab[0]]) @ opt[ab[1]],
            view_i=views[ab[0]], voxel_size=voxel_size, min_fitness=min_fitness, colored_icp=colored_icp,
            max_violation=max_violation, icp_stages=icp_stages[-1:], icp_backend=icp_backend,
            icp_iterations=overlap_iterations, target_icp=None if targets is None else targets[ab[0]],
            icp_tolerance=icp_tolerance), todo, workers)
        extra = [p for p in extra if not p.failed]
        if extra:
            pairs += extra
            opt = optimise_pose_graph(main, pairs, ref, voxel_size)
    opt = reject_disagreeing_edges(n, pairs, ref, opt, voxel_size, max_edge_deg, max_edge_m)
    for v, pose in opt.items():
        raw[v] = pose
    return raw, pairs
