"""Multi-view pose graph over registered pairs, optimised with Open3D's global optimisation (line process)."""

from __future__ import annotations

from collections import deque

import numpy as np
import open3d as o3d

from supportmap.registration.pairwise import PairReport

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
