"""A 3D view of a result in rerun (https://rerun.io): the map, the cameras, the objects, support and order.

    supportmap run SEQ --out OUT --rerun OUT.rrd      # written beside the result
    supportmap view OUT [--seq SEQ] [--rrd FILE] [--spawn]

Entities (world frame, +z up):

- ``world/map``: the fused map's points in their colours; ``world/objects/points``: every region's points
  coloured by global region (the class ids of an annotation context, so hovering shows id and name);
- ``world/cameras/<view>``: each view as a pinhole with its colour image, depth and region image;
- ``world/objects/boxes``: every object's gravity-aligned box, labelled with its id and name;
- ``world/support``: arrows from supporter to supported, coloured by type (below, side, containment);
- ``world/order``: the chosen target's order as numbered boxes and a path through them;
- ``support_graph``: the fused support graph (rerun's graph view).

rerun-sdk is an optional extra (``pip install 'supportmap[viz]'``); without it the commands say so.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from pathlib import Path
from types import ModuleType

import numpy as np

from supportmap.datasets.atomic import umask
from supportmap.datasets.errors import ConfigError
from supportmap.datasets.types import View
from supportmap.results import Results, printable

TYPE_RGB = {"below": (40, 200, 40), "side": (255, 140, 0), "containment": (40, 120, 255)}
ORDER_RGB = (255, 40, 40)


def require_rerun() -> ModuleType:
    """The rerun module, or ConfigError saying how to install it (the commands call it before any work)."""
    try:
        import rerun as rr
    except ImportError:
        raise ConfigError("the 3D view needs rerun-sdk: pip install 'supportmap[viz]' (or pip install rerun-sdk)") \
            from None
    return rr




def _palette(n: int) -> np.ndarray:
    from supportmap.overlays import palette

    return palette(n)


def log_result(rec, res: Results, views: list[View] | None = None, target: int | None = None) -> None:
    """Log everything of ``res`` into the recording stream ``rec`` (``views``: the input views, for images)."""
    rr = require_rerun()
    names = {int(k): printable(v) for k, v in res.names.items()}
    regions = {int(r["id"]): r for r in res.support.get("regions", [])}
    n = max(regions, default=0)
    pal = _palette(n)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world", rr.AnnotationContext([
        rr.AnnotationInfo(id=g, label=f"{g} {names.get(g, r.get('class', ''))}".strip(), color=tuple(int(c) for c in pal[g]))
        for g, r in regions.items()]), static=True)
    if len(res.map_points):
        rec.log("world/map", rr.Points3D(res.map_points, colors=res.map_colors, radii=0.002), static=True)

    # cameras: pose, pinhole, images
    for k, (name, pose) in enumerate(zip(res.view_names, res.poses)):
        if pose is None:
            continue
        path = f"world/cameras/{printable(name)}"
        rec.log(path, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]), static=True)
        view = views[k] if views is not None else None
        reg = res.regions[k] if k < len(res.regions) else None
        if view is not None:
            intr = view.intrinsics
            rec.log(path, rr.Pinhole(focal_length=[intr.fx, intr.fy], principal_point=[intr.cx, intr.cy],
                                     resolution=[intr.width, intr.height], image_plane_distance=0.1), static=True)
            rec.log(f"{path}/color", rr.Image(view.color), static=True)
            rec.log(f"{path}/depth", rr.DepthImage(view.depth, meter=1.0), static=True)
        if reg is not None:
            rec.log(f"{path}/regions", rr.SegmentationImage(np.asarray(reg, np.uint16)), static=True)

    # objects: points per region, boxes
    if views is not None and res.regions:
        from supportmap.multiview.objects import region_points

        posed = [dataclasses.replace(v, pose=p) for v, p in zip(views, res.poses)]
        pts, gids = region_points(posed, res.regions)
        if len(pts):
            rec.log("world/objects/points", rr.Points3D(pts, class_ids=gids.astype(np.uint16), radii=0.0025),
                    static=True)
    placed = [g for g, r in regions.items() if "bbox" in r]
    if placed:
        rec.log("world/objects/boxes", rr.Boxes3D(
            centers=[regions[g]["bbox"]["center"] for g in placed],
            half_sizes=[[e / 2 for e in regions[g]["bbox"]["extent"]] for g in placed],
            rotation_axis_angles=[rr.RotationAxisAngle(axis=[0, 0, 1], radians=regions[g]["bbox"]["yaw"])
                                  for g in placed],
            class_ids=placed, labels=[f"{g} {names.get(g, regions[g]['class'])}" for g in placed]), static=True)

    # support arrows, supporter -> supported
    rel = [r for r in res.support.get("global", []) if "centroid" in regions.get(int(r["supporter"]), {})
           and "centroid" in regions.get(int(r["supported"]), {})]
    if rel:
        a = np.array([regions[int(r["supporter"])]["centroid"] for r in rel])
        b = np.array([regions[int(r["supported"])]["centroid"] for r in rel])
        rec.log("world/support", rr.Arrows3D(origins=a, vectors=b - a, colors=[TYPE_RGB.get(r["type"], (255, 255, 255))
                                                                             for r in rel],
                                            labels=[f"{r['type']} f={r.get('frequency', '')}" for r in rel]),
                static=True)

    # the order of the chosen target
    chosen = next((o for o in res.orders if target is None or int(o["target"]) == int(target)), None)
    if chosen is not None:
        seqn = [int(g) for g in chosen["order"]] + [int(chosen["target"])]
        seqn = [g for g in seqn if "bbox" in regions.get(g, {})]
        if seqn:
            rec.log("world/order", rr.Boxes3D(
                centers=[regions[g]["bbox"]["center"] for g in seqn],
                half_sizes=[[e / 2 + 0.005 for e in regions[g]["bbox"]["extent"]] for g in seqn],
                rotation_axis_angles=[rr.RotationAxisAngle(axis=[0, 0, 1], radians=regions[g]["bbox"]["yaw"])
                                      for g in seqn],
                colors=[ORDER_RGB] * len(seqn),
                labels=[f"{k}. {g}" for k, g in enumerate(seqn[:-1], 1)] + [f"target {seqn[-1]}"]), static=True)
            if len(seqn) > 1:
                rec.log("world/order/path", rr.LineStrips3D([[regions[g]["centroid"] for g in seqn]],
                                                            colors=[ORDER_RGB]), static=True)

    # the support graph
    ids = sorted(regions)
    if ids:
        rec.log("support_graph", rr.GraphNodes([str(g) for g in ids],
                                               labels=[f"{g} {names.get(g, regions[g]['class'])}" for g in ids]),
                static=True)
        edges = [(str(r["supporter"]), str(r["supported"])) for r in res.support.get("global", [])]
        if edges:
            rec.log("support_graph", rr.GraphEdges(edges, graph_type="directed"), static=True)


def write_recording(path: str | Path, res: Results, views: list[View] | None = None,
                    target: int | None = None) -> Path:
    """Write ``res`` as a rerun recording ``path`` (through a temporary file beside it and a rename)."""
    rr = require_rerun()
    path = Path(path)
    if path.suffix != ".rrd":
        raise ConfigError(f"{path}: a rerun recording is a .rrd file")
    if path.is_dir():
        raise ConfigError(f"{path}: is a folder; name the .rrd file to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-{os.getpid()}-", suffix=".rrd", dir=path.parent)
    os.close(fd)
    try:
        rec = rr.RecordingStream("supportmap", recording_id=f"supportmap-{path.stem}")
        rec.save(tmp)
        log_result(rec, res, views, target)
        rec.flush()
        rec.disconnect()
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def spawn_viewer(res: Results, views: list[View] | None = None, target: int | None = None) -> None:
    """Open the rerun viewer on ``res`` (needs a screen)."""
    rr = require_rerun()
    rec = rr.RecordingStream("supportmap")
    rec.spawn()
    log_result(rec, res, views, target)
    rec.flush()
