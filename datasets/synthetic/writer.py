"""Generate a synthetic scene end to end (layout, physics, ground truth, capture) and write it natively."""

from __future__ import annotations

import json
import logging
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Callable

import numpy as np

from supportmap.datasets.atomic import atomic_folder
from supportmap.datasets.errors import DataFormatError, SupportMapError
from supportmap.datasets.native import metres_to_depth, scene_to_json, write_camera, write_png, write_poses
from supportmap.datasets.synthetic.appearance import (
    PRINTED_STYLES, appearance_textures, draw_appearance, lighting_record,
)
from supportmap.datasets.synthetic.bodies import SceneLayout, layout_to_dict
from supportmap.datasets.synthetic.capture import sparse_poses
from supportmap.datasets.synthetic.domains import BASE, Domain, parse_domains, resolve_domain
from supportmap.datasets.synthetic.handbuilt import hand_built_layout
from supportmap.datasets.synthetic.layout import random_layout
from supportmap.datasets.synthetic.noise import (
    STEREO_BASELINE, color_noise, kinect_noise, stereo_intrinsics, stereo_noise,
)
from supportmap.datasets.synthetic.physics import build_sim, free_poses, scene_xml, set_state
from supportmap.datasets.synthetic.piles import GEOMETRY_MOVE_TOL, geometry_layout
from supportmap.datasets.synthetic.scanned import ROLLING as SCANNED_ROLLING
from supportmap.datasets.synthetic.scanned import SOURCE as SCANNED_SOURCE
from supportmap.datasets.synthetic.scanned import assets_root, scanned_kinds, scanned_layout
from supportmap.datasets.synthetic.render import (
    Frame, Lighting, circle_poses, frontal_pose, look_at, make_renderer, render,
)
from supportmap.datasets.synthetic.textures import make_texture
from supportmap.datasets.synthetic.truth import MOVE_TOL, Truth, UnstableSceneError, physics_truth, settle
from supportmap.datasets.types import CameraIntrinsics, ObjectInfo, SceneAnnotations, StructureClass

log = logging.getLogger(__name__)

MAX_ATTEMPTS = 12  # layouts redrawn when the props do not come to rest
PROJECTOR_OFFSET = 0.075  # metres, Kinect v1 IR projector beside the IR camera (Khoshelham & Elberink 2012)
TEMPLATE_SIZE = 160  # template images are rendered in a 160x160 window with the Kinect focal length


@dataclass
class BuiltScene:
    """A layout settled by physics with its ground truth."""

    layout: SceneLayout
    xml: str
    qpos: np.ndarray
    truth: Truth
    attempts: int


def build_scene(seed: int, n_props: tuple[int, int] | int | None = None, settle_seconds: float = 1.0,
                truth_seconds: float = 1.5, max_attempts: int = MAX_ATTEMPTS,
                arrangements: list[str] | None = None, geometry: bool = False, scanned: bool = False) -> BuiltScene:
    """Draw a random layout, settle it and compute its physics ground truth (redrawn while unstable).

    ``geometry``: the geometry domain's layouts (piles.py; ``arrangements`` then does not apply);
    ``scanned``: the scanned domain's (scanned.py; with ``geometry``, mixed with the geometry domain's).
    """
    last = None
    for attempt in range(max_attempts):
        rng = np.random.default_rng([seed, attempt])
        try:
            if scanned:
                layout = scanned_layout(rng, n_props, geometry=geometry)
            elif geometry:
                layout = geometry_layout(rng, n_props)
            else:
                layout = random_layout(rng, n_props, arrangements=arrangements)
        except ValueError as exc:
            raise SupportMapError(str(exc)) from None
        try:
            return settle_layout(layout, settle_seconds, truth_seconds, attempt + 1,
                                 move_tol=GEOMETRY_MOVE_TOL if geometry else MOVE_TOL)
        except UnstableSceneError as exc:
            log.debug("seed %d attempt %d redrawn: %s", seed, attempt, exc)
            last = exc
    raise UnstableSceneError(f"seed {seed}: no stable layout in {max_attempts} attempts (last: {last})")


def settle_layout(layout: SceneLayout, settle_seconds: float = 1.0, truth_seconds: float = 1.5,
                  attempts: int = 1, move_tol: float = MOVE_TOL) -> BuiltScene:
    """Settle a given layout and compute its ground truth (a prop moved by more than ``move_tol`` m)."""
    xml = scene_xml(layout)
    sim = build_sim(xml)
    rolling = frozenset(b.id for b in layout.props if b.kind == "ball" or b.id in _rolling_scanned(layout))
    qpos = settle(sim, settle_seconds, rolling=rolling)
    truth = physics_truth(sim, layout, qpos, truth_seconds, move_tol=move_tol)
    return BuiltScene(layout, xml, qpos, truth, attempts)


def _rolling_scanned(layout: SceneLayout) -> set[int]:
    """Scanned props that may roll while settling (lemons), as balls do."""
    return {i for i, k in scanned_kinds(layout).items() if k in SCANNED_ROLLING}


def annotations(scene: BuiltScene) -> SceneAnnotations:
    """scene.json content: every body as an object, physics support, must_remove for every prop, precedence."""
    objects = [ObjectInfo(b.id, b.name, StructureClass(b.cls)) for b in sorted(scene.layout.bodies, key=lambda b: b.id)]
    return SceneAnnotations(objects, list(scene.truth.support), dict(scene.truth.must_remove),
                            [tuple(p) for p in scene.truth.precedence],
                            {"arrangements": list(scene.layout.arrangements)})


def _settled_poses(scene: BuiltScene) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    sim = build_sim(scene.xml)
    set_state(sim, scene.qpos)
    return free_poses(sim)


def capture_poses(scene: BuiltScene, n_views: int, frontal: bool, rng: np.random.Generator, radius: float = 1.05,
                  height: float = 0.6, jitter: float = 0.03) -> list[np.ndarray]:
    """Camera-to-world poses: ordered around a circle, or (frontal) one view or a short arc from the front."""
    centre = np.asarray(scene.layout.centre)
    if not frontal:
        return circle_poses(centre, n_views, rng, radius, height, jitter)
    if n_views == 1:
        return [frontal_pose(centre, rng, jitter=jitter)]
    angles = np.linspace(-np.pi / 2 - 0.35, -np.pi / 2 + 0.35, n_views)
    return [look_at(centre + np.array([0.95 * np.cos(a), 0.95 * np.sin(a), 0.55]), centre) for a in angles]


def _templates(scene: BuiltScene, poses: dict, textures: dict, intr: CameraIntrinsics, root: Path,
               n: int = 4, face_prints: frozenset[int] = frozenset(), light: Lighting | None = None) -> None:
    """templates/<id>/NN.png: each prop rendered alone from ``n`` viewpoints around it, cropped to the object."""
    half = TEMPLATE_SIZE / 2 - 0.5
    window = CameraIntrinsics(TEMPLATE_SIZE, TEMPLATE_SIZE, intr.fx, intr.fy, half, half, intr.depth_scale)
    if light is not None:
        light = replace(light, shadows=False)
    for b in scene.layout.props:
        r = make_renderer([b], poses, textures, face_prints)
        pos = poses[b.id][0]
        extent = max(max(g.size) + float(np.linalg.norm(g.pos)) for g in b.geoms)
        dist = max(0.5, window.fx * 2.6 * extent / TEMPLATE_SIZE)  # the object fills about 3/4 of the window
        tdir = root / "templates" / str(b.id)
        tdir.mkdir(parents=True)
        for k in range(n):
            ang = 2 * np.pi * k / n + 0.3
            eye = pos + dist * np.array([np.cos(ang) * 0.82, np.sin(ang) * 0.82, 0.57])
            frame = render(r, window, look_at(eye, pos), light=light)
            v, u = np.nonzero(frame.labels)
            if v.size == 0:
                continue
            m = 4
            crop = frame.color[max(0, v.min() - m):v.max() + m + 1, max(0, u.min() - m):u.max() + m + 1]
            write_png(tdir / f"{k:02d}.png", np.clip(np.rint(crop * 255), 0, 255).astype(np.uint8))


def scaled_intrinsics(intr: CameraIntrinsics, width: int, height: int) -> CameraIntrinsics:
    """``intr`` for the same field of view at ``width`` x ``height`` pixels."""
    sx, sy = width / intr.width, height / intr.height
    return CameraIntrinsics(int(width), int(height), intr.fx * sx, intr.fy * sy, (intr.cx + 0.5) * sx - 0.5,
                            (intr.cy + 0.5) * sy - 0.5, intr.depth_scale)


def write_scene(scene: BuiltScene, out: Path, seed: int, n_views: int = 10, frontal: bool = False,
                radius: float = 1.05, height: float = 0.6, jitter: float = 0.03, noise: bool = True,
                templates: int = 4, domain: Domain = BASE, size: tuple[int, int] | None = None) -> Path:
    """Render ``scene`` from the capture path and write the native folder ``out`` (replaced atomically).

    ``domain``: what differs from the base scenes (domains.py); ``size``: (width, height) of the images,
    the camera's field of view kept.
    """
    out = Path(out)
    if n_views < 1:
        raise SupportMapError(f"{out}: n_views must be at least 1, got {n_views}")
    rng = np.random.default_rng([seed, 7919])
    intr = stereo_intrinsics() if domain.stereo else CameraIntrinsics.kinect_v1()
    if size is not None:
        if min(size) < 16:
            raise SupportMapError(f"{out}: image size must be at least 16x16, got {size[0]}x{size[1]}")
        intr = scaled_intrinsics(intr, *size)
    poses = _settled_poses(scene)
    record = domain.record()
    light, prints = None, frozenset()
    if domain.printed:
        layout, styles, light = draw_appearance(scene.layout, np.random.default_rng([seed, 7919, 1]))
        scanned = scanned_kinds(scene.layout)
        if scanned:  # scanned props keep their own look (their texture is the real print)
            own = {b.id: b for b in scene.layout.bodies if b.id in scanned}
            layout = replace(layout, bodies=[own.get(b.id, b) for b in layout.bodies])
            styles = {i: ("scanned" if i in scanned else s) for i, s in styles.items()}
        scene = replace(scene, layout=layout)
        textures = appearance_textures(layout, styles)
        prints = frozenset(i for i, s in styles.items() if s in PRINTED_STYLES)
        record.update(styles={str(k): v for k, v in sorted(styles.items())}, lighting=lighting_record(light))
    else:
        textures = {b.id: make_texture(b) for b in scene.layout.bodies}
    renderer = make_renderer(scene.layout.bodies, poses, textures, prints)
    if domain.sparse:
        cams, info = sparse_poses(np.asarray(scene.layout.centre), n_views,
                                  np.random.default_rng([seed, 7919, 2]))
        circular = info["circular"]
        record["capture"] = info
    else:
        cams = capture_poses(scene, n_views, frontal, rng, radius, height, jitter)
        circular = not frontal and n_views > 2
    if domain.stereo:
        record["sensor"] = {"profile": "active stereo", "baseline_m": STEREO_BASELINE, "focal_px": intr.fx}
    if domain.geometry:
        record["move_tol_m"] = GEOMETRY_MOVE_TOL
    if domain.scanned:
        record["scanned"] = {"source": SCANNED_SOURCE,
                             "props": {str(k): v for k, v in sorted(scanned_kinds(scene.layout).items())}}
    offset = STEREO_BASELINE if domain.stereo else PROJECTOR_OFFSET
    with atomic_folder(out) as tmp:
        for sub in ("color", "depth", "labels"):
            (tmp / sub).mkdir()
        for i, pose in enumerate(cams):
            frame: Frame = render(renderer, intr, pose, projector=offset if noise else None, light=light)
            if not noise:
                depth = frame.depth
            elif domain.stereo:
                depth = stereo_noise(frame.depth, frame.cos_view, frame.color, frame.specular, rng, frame.shadow,
                                     intr.fx)
            else:
                depth = kinect_noise(frame.depth, frame.cos_view, frame.color, frame.specular, rng, frame.shadow)
            color = color_noise(frame.color, rng) if noise else np.clip(np.rint(frame.color * 255), 0, 255).astype(np.uint8)
            write_png(tmp / "color" / f"{i:06d}.png", color)
            write_png(tmp / "depth" / f"{i:06d}.png", metres_to_depth(depth, intr.depth_scale))
            write_png(tmp / "labels" / f"{i:06d}.png", frame.labels.astype(np.uint16))
        write_camera(tmp / "camera.json", intr, circular=circular)
        write_poses(tmp / "poses.txt", cams)
        (tmp / "scene.json").write_text(json.dumps(scene_to_json(annotations(scene)), indent=1) + "\n")
        (tmp / "simulation.xml").write_text(scene.xml)
        sim_state = {"layout": layout_to_dict(scene.layout), "qpos": [float(v) for v in scene.qpos],
                     "seed": int(seed), "attempts": scene.attempts,
                     "moved": {str(k): v for k, v in scene.truth.moved.items()},
                     "contained": {str(k): v for k, v in scene.truth.contained.items() if v}}
        if not domain.is_base:  # base scenes stay byte for byte as they were before domains existed
            sim_state["domain"] = record
        (tmp / "simulation.json").write_text(json.dumps(sim_state, indent=1) + "\n")
        if templates:
            _templates(scene, poses, textures, intr, tmp, templates, prints, light)
    return out


def generate_sequence(out: Path, seed: int, n_views: int = 10, frontal: bool = False,
                      n_props: tuple[int, int] | int | None = None, radius: float = 1.05, height: float = 0.6,
                      jitter: float = 0.03, noise: bool = True, templates: int = 4,
                      arrangements: list[str] | None = None, domain: str | list[str] | None = None,
                      size: tuple[int, int] | None = None) -> Path:
    """Generate one physics-settled clutter scene and write it as a native folder at ``out``.

    ``n_props`` fixes the prop count (or a range); ``arrangements`` (e.g. ["stack3", "leaning"]) fixes what is
    placed; ``radius``/``height``/``jitter`` shape the circular capture path; ``templates`` views per prop.
    ``domain``: names from DOMAINS (e.g. "printed,sparse"; None = base); the sparse domain draws 3 to
    min(8, ``n_views``) views itself. ``size``: (width, height) of the images.
    """
    _check_arrangements(domain, arrangements)
    dom = resolve_domain(domain, seed)
    scene = build_scene(seed, n_props, arrangements=arrangements, geometry=dom.geometry, scanned=dom.scanned)
    return write_scene(scene, out, seed, n_views, frontal, radius, height, jitter, noise, templates, dom, size)


def _check_arrangements(domain: str | list[str] | None, arrangements: list[str] | None) -> None:
    """Fixed arrangements and the geometry or scanned domain (or mixed, which may draw geometry) exclude each
    other; the scanned domain's meshes must be installed (a clear error before any scene is drawn)."""
    names = parse_domains(domain)
    if arrangements and {"geometry", "mixed", "scanned"} & set(names):
        raise SupportMapError("the geometry and scanned domains (and mixed, which may draw geometry) place their "
                              "own arrangements: --arrangement does not apply")
    if "scanned" in names:
        assets_root()


def hand_built(name: str, out: Path, n_views: int = 1, seed: int = 0, noise: bool = True) -> Path:
    """Write hand-built scene ``name`` (see handbuilt.py) with ``n_views`` views (1 = frontal)."""
    try:
        layout = hand_built_layout(name, seed)
    except KeyError:
        raise DataFormatError(out, f"unknown hand-built scene {name!r}") from None
    scene = settle_layout(layout)
    return write_scene(scene, out, seed, n_views, frontal=(n_views == 1), noise=noise)


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene ``index`` of a dataset generated with ``seed``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _one(args: tuple) -> str:
    out, seed, n_views, frontal, arrangements, domain, size, templates = args
    return str(generate_sequence(Path(out), seed, n_views, frontal, arrangements=arrangements, domain=domain,
                                 size=size, templates=templates))


def generate_dataset(out: Path, n_scenes: int, n_views: int, seed: int, frontal: bool = False, workers: int = 2,
                     on_done: Callable[[Path], None] | None = None,
                     arrangements: list[str] | None = None, domain: str | list[str] | None = None,
                     size: tuple[int, int] | None = None, templates: int = 4) -> list[Path]:
    """Generate scenes out/scene_000 ... in ``workers`` processes; scene i uses scene_seed(seed, i).

    ``domain`` applies to every scene ("mixed" draws its combination per scene from the scene's seed).
    """
    out = Path(out)
    _check_arrangements(domain, arrangements)  # an unknown domain fails before any process starts
    jobs = [(str(out / f"scene_{i:03d}"), scene_seed(seed, i), n_views, frontal, arrangements, domain, size,
             templates) for i in range(n_scenes)]
    if workers <= 1:
        paths = []
        for job in jobs:
            paths.append(Path(_one(job)))
            if on_done:
                on_done(paths[-1])
        return paths
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_one, job) for job in jobs]
        for fut in as_completed(futures):
            p = Path(fut.result())
            if on_done:
                on_done(p)
    return [Path(j[0]) for j in jobs]
