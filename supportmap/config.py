"""Typed configuration: one pydantic model per stage, nested in one root, loadable from YAML.

Algorithms never see these objects: the settings factories of supportmap/stages.py turn each
section into the keyword arguments of one stage function, naming every keyword. Every tunable
number of a stage is a field here with one default, equal to the function's own default
(tests/test_config_defaults.py checks it), so the Python API and the CLI give the same answer.
There is one seed, the top-level ``seed`` (a section's old ``seed:`` key is a ConfigError naming
it). Every result folder gets the resolved config written beside it (config.yaml).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from supportmap.datasets.errors import ConfigError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a misspelt key is an error, not silently ignored


class RegistrationConfig(_Section):
    """Registration stage (registration/); every field is a keyword of register_sequence."""

    backend: Literal["sift-icp", "kiss-icp", "colmap"] = "sift-icp"
    voxel_size: float = Field(0.01, description="ICP voxel size in metres (Kinect noise ~1 cm at 2 m)")
    sift_features: int = Field(1500, description="SIFT keypoints per view")
    sift_scale: float = Field(0.5, description="image scale for SIFT (OpenCV doubles the image first, so 0.5 "
                                               "keeps the native octave at a quarter of the cost)")
    ratio_test: float = Field(0.75, description="Lowe's ratio test")
    ransac_iterations: int = Field(1000, description="RANSAC hypotheses over Kabsch fits")
    ransac_threshold: float = Field(0.02, description="3D inlier distance for RANSAC, metres (7-Scenes colour "
                                                      "and depth are 10-25 px apart at edges)")
    min_inliers: int = Field(10, description="a pair with fewer RANSAC inliers is failed (correct 36-degree "
                                             "synthetic pairs have 13-60, wrong consensus is caught by the checks below)")
    min_fitness: float = Field(0.2, description="a pair with lower ICP fitness is failed (correct 36-degree "
                                                "synthetic pairs: 0.25-0.35; wrong ones mostly < 0.13)")
    max_violation: float = Field(0.15, description="a pair whose aligned points fall in the other view's free "
                                                   "space more often than this is failed (correct pairs < 0.10)")
    relaxed_ratio_test: float = Field(0.9, description="ratio test of the second matching try for a failed pair")
    overlap_edges: int = Field(2, description="extra pose-graph edges per view to earlier overlapping views "
                                              "(ATE over 40 7-Scenes frames 4.6 -> 3.4 cm)")
    min_overlap: float = Field(0.3, description="fraction of a view's points on the other view's surface for an "
                                                "overlap edge")
    colored_icp: bool = Field(False, description="use coloured ICP instead of point-to-plane")
    cloud_stride: int = Field(4, description="pixel stride of the ICP clouds (160x120 grid at 640x480)")
    icp_points: int = Field(5000, description="ICP source points per view, evenly thinned (5000 halves the "
                                              "synthetic translation error of 3000; neutral on 7-Scenes)")
    max_depth: float = Field(2.5, description="ICP ignores depth readings beyond this (metres): Kinect noise "
                             "grows with depth squared (7-Scenes ATE, 40 frames: 3.5 cm at 4 m, 3.0 cm at 2.5 m)")
    ransac_models: int = Field(3, description="consensus sets found per pair by sequential RANSAC; the one whose "
                               "cloud lands best on the other view's depth is refined (a tiled floor gave 2 of 20 "
                               "generated scenes a wrong consensus with 3x the true one's inliers)")
    photometric: Literal["auto"] | bool = Field(
        "auto", description="refine neighbouring pairs by direct photometric alignment after ICP; auto = "
        "when colour and depth are registered (CameraIntrinsics.depth_registered: not 7-Scenes). Generated "
        "scenes: median ATE 2.8 -> 0.8 mm; TUM pair rotation 0.99 -> 0.42 deg; 7-Scenes, whose colour and "
        "depth are not registered, 12 frames 1.8 -> 2.0 cm when forced on")
    photometric_solver: Literal["sparse", "open3d"] = Field(
        "sparse", description="sparse = registration/photometric.py (up to 3000 high-gradient pixels, ~0.015 s "
        "CPU per pair; generated scenes median ATE 0.8 mm, TUM 0.42 deg); open3d = Open3D's dense colour-term "
        "RGB-D odometry at half resolution (~0.15 s; 1.3 mm, TUM 0.29 deg)")
    icp_solver: Literal["scipy", "open3d"] = Field(
        "scipy", description="scipy = registration/icp.py, one k-d tree per view built once (Open3D's "
        "transforms within 0.1 mm / 0.01 deg); open3d = Open3D's point-to-plane ICP")
    icp_iterations: int = Field(30, ge=1, description="ICP iterations per stage of a pair (15 raised the 40-frame "
                                "7-Scenes ATE from 3.5 to 4.1 cm)")
    overlap_iterations: int = Field(20, ge=1, description="ICP iterations of an extra overlap edge, started from "
                                    "the optimised poses (40 frames: 2.97 cm at 30, 2.96 at 20, 3.11 at 10)")
    icp_tolerance: tuple[float, float] = Field(
        (1e-4, 1e-5), description="ICP's stop test (relative fitness change, inlier RMSE change in metres): "
        "stops once it has settled (ICP CPU -30 %, same 7-Scenes ATE); Open3D's own default is (1e-6, 1e-6)")
    extra_edges: int = Field(0, description="also register views 2..1+extra_edges apart (extra pose-graph edges); "
                                            "0 measured best on 7-Scenes")
    global_fallback: bool = Field(True, description="FPFH + RANSAC global registration for failed adjacent pairs")
    min_view_points: int = Field(100, ge=1, description="a view with fewer points in its registration cloud is "
                                 "left out by name (a 64x48 view has 0, a generated 640x480 view ~6800)")
    min_confirming_matches: int = Field(3, ge=0, description="an FPFH alignment of two views that both have 30+ "
                                        "SIFT features is kept only when this many SIFT matches agree with it "
                                        "within 4 cm (two unrelated OSD captures: 0 of 16)")
    colmap_fallback: bool = Field(False, description="pycolmap SfM for views nothing else registers (slow)")
    levelled_views: int = Field(12, ge=0, description="captures of at most this many views get the levelled "
                                "wide-baseline search (registration/levelled.py) for views SIFT leaves apart and "
                                "for the failed neighbours of a circular capture; 0 = off (a 4-view 90-degree "
                                "circle: 4 of 4 views within 0.4 cm, SIFT alone 2-3 of 4)")
    wide_refine_deg: float = Field(40.0, ge=0, description="registered pairs turned more than this are made level "
                                   "on both support planes and refined projectively when that explains both "
                                   "depths better (nearest-neighbour ICP is biased by cm at 60-115 degrees)")
    gravity: bool = Field(True, description="rotate the world so the dominant support plane's normal is +z")
    gravity_vector: tuple[float, float, float] | None = Field(
        None, description="the gravity (down) vector in camera coordinates of view 0 (`--gravity GX,GY,GZ`): +z "
        "is minus it, no plane is searched; for views whose support plane cannot be found (registration then "
        "stops with GravityError rather than infer support in a tilted frame)")
    camera_pose: str | None = Field(None, description="text file with a 4x4 camera-to-world pose of view 0 in a "
                                    "+z-up frame (`--camera-pose FILE`); the registered views are placed by it")
    icp_stages: tuple[float, ...] = Field(
        (4.0, 1.5), description="ICP correspondence distances per stage, in voxel sizes (coarse to fine); "
        "registration/sequence.py's value, not re-measured here")
    gravity_voxel_size: float = Field(0.04, description="voxel size of the cloud the support plane is searched "
                                      "in for gravity, metres (registration/sequence.py's value)")
    overlap_bridges: bool = Field(True, description="link views apart by SIFT overlap whatever their file order "
                                  "(shuffled captures; registration/sequence.py)")
    colour_factor: float = Field(4.0, ge=0, description="a pair whose aligned colours disagree by this factor "
                                 "over the usual is failed (a wrong alignment or another scene's view; 0 = off; "
                                 "registration/sequence.py's value)")
    check_intrinsics: bool = Field(True, description="warn when another fx or fy explains the pairs better")
    wide_angle_deg: float = Field(60.0, ge=0, description="pairs turned more than this count as wide-baseline "
                                  "(registration/sequence.py's value)")
    map_voxel_size: float = Field(0.005, description="voxel size of the fused point cloud map_points.ply")


class SegmentationConfig(_Section):
    """Per-view regions (inference/segmentation.py, merge.py)."""

    regions: Literal["segment", "labels"] = Field(
        "segment", description="segment = RGB-D segmentation; labels = ground-truth label images (thesis' "
        "ground-truth regions setting)")
    min_region_pixels: int = Field(200, description="regions smaller than this are dropped (labels) or join "
                                   "their nearest neighbour (segment)")
    merge: bool = Field(True, description="run the learned merge step (models/segmentation_merge.npz)")
    merge_model: str | None = Field(None, description="merge model .npz; None = the shipped one")
    merge_threshold: float = Field(0.5, description="P(same object) above which adjacent segments merge")
    merge_rounds: int = Field(3, description="merge rounds, features recomputed after each")
    min_segment: int = Field(4, description="smallest over-segment kept, half-resolution cells (measured "
                             "by tools/bench_segmentation.py)")
    chroma: float = Field(14.0, description="colour-edge threshold, CIE a*b* distance (ΔE 10-15 is clearly "
                          "visible); 0 = geometry only")
    factor: int = Field(2, description="work at 1/factor resolution (speed)")
    cross_view: bool = Field(False, description="segmentation across views (multiview/cross_view.py): regions merged "
                             "where other registered views see one smooth surface and none a step or crease (merge "
                             "only; the leave-one-domain-out choice of tools/bench_cross_view.py --lodo among off, "
                             "merge, merge+cut and two threshold variants). Held-out report seeds 6000+ (4 scenes x 6 "
                             "views per domain), pooled over printed, geometry, sparse and stereo: objects with exactly "
                             "one global region 0.472 -> 0.489, type-aware 0.761 -> 0.776 (trivial baseline 0.625 -> "
                             "0.636); but targets with something to remove picked undisturbed fall on held-out base "
                             "seed 9400 (84.6 -> 71.8%) and printed seed 6000 (39.5 -> 18.4%), so it stays off; "
                             "docs/cross_view.md")
    cross_view_cut: bool = Field(False, description="with cross_view, also cut a region where another view sees its "
                                 "parts on separate surfaces (not chosen leave-one-domain-out: lost objects on the "
                                 "tune seeds of printed and stereo; docs/cross_view.md)")
    flat_height: float = Field(0.004, description="parts of a support plane standing out of it by more than "
                               "this (m) are segmented as flat items (magazines 7-9 mm); 0 = off "
                               "(docs/segmentation.md)")
    fragment_pixels: int = Field(800, description="after merging, regions under this many pixels join their "
                                 "most probable neighbour (edge fragments of 300-700 px, border slivers); "
                                 "0 = off (docs/segmentation.md)")
    fragment_threshold: float = Field(0.2, description="P(same object) a fragment's best neighbour needs")
    plane_jump: float = Field(0.5, description="adjacent segments on a plane are never merged when more than "
                              "this share of their boundary is a depth jump (inference/segmentation.py's value)")
    min_boundary: int = Field(4, ge=1, description="adjacent segments sharing fewer boundary cells than this are "
                              "never merged (inference/segmentation.py's value)")

    def segment_kwargs(self) -> dict:
        """Keyword arguments of supportmap.inference.segmentation.segment_view (without ``model``, ``up`` and the
        run's ``seed``): every tunable keyword, named."""
        return {"merge_threshold": self.merge_threshold, "merge_rounds": self.merge_rounds,
                "min_pixels": self.min_region_pixels, "min_segment": self.min_segment, "chroma": self.chroma,
                "factor": self.factor, "flat_height": self.flat_height, "fragment_pixels": self.fragment_pixels,
                "fragment_threshold": self.fragment_threshold, "plane_jump": self.plane_jump,
                "min_boundary": self.min_boundary}


class DetectionConfig(_Section):
    """Target detection from templates (inference/detection.py; thesis 2.4, Procedure 1)."""

    th_contri: float = Field(0.1, description="segments holding under this share of the inliers are dropped "
                             "(thesis: 10 %)")
    th_inliers: int = Field(7, description="fewer inliers = not found (thesis: 7; measured on generated "
                            "scenes: 10 loses recall, no absent object is found with 7)")
    th_distance: float = Field(100.0, description="blobs farther than this from the main blob are dropped, "
                               "pixels (thesis: 100)")
    ratio: float = Field(0.85, description="Lowe's ratio test (Lowe 2004: 0.8; 0.85 measured on generated "
                         "scenes: recall up, no absent object found)")
    geometry: Literal["homography", "fundamental", "both"] = Field("homography", description="RANSAC model")
    contrast: float = Field(0.01, description="SIFT contrast threshold (OpenCV default 0.04; lower for weak "
                            "textures, measured by tools/bench_detection.py)")
    upscale: float = Field(2.0, description="enlarge the view before SIFT so small props yield keypoints")
    colour: bool = Field(True, description="colour cue when SIFT keeps under th_inliers inliers (20 generated "
                         "circular scenes: recall 0.26 -> 0.95 at precision 0.96, tools/bench_detection.py)")
    th_colour: float = Field(0.6, description="HSV-histogram Bhattacharyya coefficient a segment needs for the "
                             "colour cue (measured: present props >= 0.59, absent ones mostly < 0.53)")
    ransac_px: float = Field(5.0, gt=0, description="RANSAC reprojection threshold, pixels (inference/detection.py's "
                             "value)")
    min_cover: float = Field(0.3, ge=0, le=1, description="a segment is dropped when under this share of its area "
                             "lies inside the detection (inference/detection.py's value)")


class RulesConfig(_Section):
    """The thresholds of Procedure 2 (thesis 3.1.2; inference/rules.py ``rules_support``), by their names there.

    Used when ``inference.method`` is ``rules``; the values are the thesis' as inference/rules.py has them.
    """

    overlap_min: float = Field(0.1, description="share of the supported footprint over the supporter for "
                               "support from below (\"horzSupport\")")
    gap_tol: float = Field(0.03, description="vertical slack for resting contact, metres (Kinect noise plus the "
                           "hidden contact strip)")
    prox_max: float = Field(1.5, description="proximity f_p under which regions are close (f_p < 1 means close, "
                            "thesis 2.5.1; 1.5 leaves room for large supporters' radii)")
    br_keep: float = Field(0.35, description="supporters below are kept when their f_br is at least this share "
                           "of the best f_br (support by several objects)")
    cnt_min: float = Field(0.25, description="f_cnt above which support is containment (a quarter: one view sees "
                           "mostly the part of a contained object that sticks out of its container)")
    depth_min: float = Field(0.5, description="f_depth above which two regions are in contact (side support)")
    sink_min: float = Field(0.01, description="a region whose visible bottom lies this far (metres, about the rim "
                            "noise) below a prop's rim comes out of it: contained")
    sink_overlap: float = Field(0.8, description="... when this share of its footprint lies within the prop's")
    beta1: float | None = Field(None, description="beta_1 of the depth-boundary score f_depth (eq. 2.2); None = the support model's learned value (shipped model: -103.45), else the thesis' -150")
    beta2: float | None = Field(None, description="beta_2 of f_depth (eq. 2.2); None = the support model's learned value (shipped model: 4.58), else the thesis' 4.5")
    lean_planarity: float = Field(0.9, description="planarity of a flat slab that may lean on a touching region")
    lean_tilt: tuple[float, float] = Field((0.15, 0.6), description="|n_z| range of a leaning slab's face normal "
                                           "(about 9-37 degrees from vertical)")
    lean_min: float = Field(0.015, description="metres its top lies further toward the touching region than its "
                            "bottom for a slab to lean on it (measured on the leaning books of 20 generated scenes)")


class InferenceConfig(_Section):
    """Per-view support inference (inference/)."""

    method: Literal["rules", "hierarchical", "map"] = Field(
        "hierarchical", description="rules = Procedure 2 (3.1.2); hierarchical = MLP, breadth-first from the "
        "target (3.1.3); map = MAP/LP baseline after Silberman et al. (3.1.1). Measured on 20 generated "
        "10-view scenes: hierarchical 88.5% type-aware multi-view on segmented regions (rules 73.4%, below "
        "the all-on-the-table baseline 75.5%), 96.6% on ground-truth regions (rules 96.9%)")
    models: str | None = Field(None, description="folder with structure.npz and support_mlp.npz; None = the "
                               "models shipped in supportmap/inference/models")
    max_points: int = Field(2000, description="3D points kept per region (speed; hulls use a quarter of them)")
    boundary_px: int = Field(2, ge=1, description="two regions touch when their pixels are this close (bridges "
                             "Kinect depth holes at object edges; inference/regions.py compute_regions)")
    band_px: int = Field(6, ge=1, description="width in pixels of the strip beside a shared boundary whose planes "
                         "f_depth compares (eq. 2.2; inference/regions.py)")
    baseline_tol: float = Field(0.01, gt=0, description="points this far (m) above a region's lowest point are its "
                                "baseline (the foot of eq. 2.5's stability test; inference/regions.py)")
    region_min_pixels: int = Field(20, ge=1, description="regions with fewer pixels get no geometry (too few points "
                                   "for a plane or hull; inference/regions.py compute_regions' min_pixels)")
    rules: RulesConfig = Field(RulesConfig(), description="Procedure 2's thresholds (method: rules)")


class MappingConfig(_Section):
    """Region mapping across views (multiview/mapping.py, region_table.py; thesis 4.3)."""

    evidence: Literal["sift", "geometric", "both"] = Field(
        "geometric", description="geometric measured best by tools/bench_mapping.py (unique 1.00, purity 1.00 "
        "on generated circular scenes; SIFT finds too few matches on props)")
    min_matches: int = Field(4, description="SIFT matches a region needs to speak (thesis: empirically chosen)")
    min_points: int = Field(10, description="co-visible 3D points a region needs (every third pixel)")
    min_share: float = Field(0.5, description="share of a region's evidence that must land in one region")
    depth_tolerance: float = Field(0.02, description="depth agreement for co-visibility, metres (Kinect noise)")
    split_share: float = Field(0.8, description="evidence share needed to merge touching regions as one split object")
    search: int = Field(12, description="image shift (pixels) tried to absorb registration error: 1 deg ~ 9 px "
                        "at 525 px focal, + 5 mm (8 -> 12: 98.1 -> 99.4 % unique under 5 mm / 1 deg noise)")
    nonadjacent: bool = Field(True, description="also join regions of non-adjacent views (registered views)")
    min_overlap: float = Field(0.5, description="shared-voxel fraction joining regions of non-adjacent views")
    max_gap: float = Field(0.08, description="3D gap under which a reappearing region joins one that left, metres")
    covisible: bool = Field(True, description="check every view against all others (thin, depth-less and "
                            "re-entering objects; unique 0.978 -> 1.00 on 20 generated scenes, tools/bench_mapping.py)")
    covisible_points: int = Field(10, description="co-visible points (every second one) joining a region to "
                                  "another component in that check (as min_points)")
    voxel_size: float = Field(0.02, description="voxel edge for 3D overlap, metres")
    ratio: float = Field(0.75, description="Lowe's ratio test of the SIFT evidence (evidence: sift or both; "
                         "multiview/mapping.py's value)")
    inlier_threshold: float = Field(0.03, description="3D distance under which a SIFT match between two views "
                                    "agrees with their poses, metres (multiview/mapping.py's value)")
    behind: float = Field(0.0, ge=0, description="a point up to this far behind the other view's surface still "
                          "votes for the region seen there, metres; 0 = only on it (multiview/mapping.py's value)")
    orphan_gap: float = Field(0.02, ge=0, description="median 3D gap under which a region no view links joins "
                              "a neighbouring view's region, metres; 0 = off (multiview/region_table.py's value)")


class FusionConfig(_Section):
    """Global support matrix (multiview/fusion)."""

    partial_support_margin: float = Field(0.2, description="rival supporters within this fraction of the "
                                          "top frequency are kept as partial support (thesis 4.4.2)")
    min_covisible_share: float = Field(0.2, ge=0.0, le=1.0, description="a pair inferred in fewer than this "
                                       "share of the views showing both regions is dropped (0 = thesis: any f_o; "
                                       "0.2 measured on 20 generated 10-view circular scenes, results/eval)")
    rival_keep_share: float = Field(0.35, ge=0.0, le=1.0, description="a rival supporter inferred by two or more "
                                    "views and more than this share of the views showing both regions is kept "
                                    "as partial support (1 = never; 0.35: every such rival on 20 generated "
                                    "10-view scenes was true)")
    side_share_factor: float = Field(0.5, ge=0.0, le=1.0, description="side support is seen only from the "
                                     "views that look along the contact: a side pair two or more views infer "
                                     "needs this times min_covisible_share (0.5; recovers leaning objects)")
    min_covisible_views: int = Field(2, ge=1, description="a pair that fewer views than this show together "
                                     "is dropped (1 = thesis: any f_o; 2 measured on 20 generated 10-view scenes, "
                                     "segmented regions: relation precision 53 -> 66 %, recall unchanged)")
    split_mixed_min_views: int = Field(2, ge=0, description="a global region that this many views show as "
                                       "local regions of different structure classes is split by class before "
                                       "fusion (0 = never; 2 measured on 20 generated 10-view scenes, segmented "
                                       "regions: the table joined to the floor; multiview/unmerge.py)")
    split_stacked_min_views: int = Field(2, ge=0, description="a global region whose local regions this many "
                                         "views infer resting on one another is split in two (0 = never; 2 measured "
                                         "on 20 generated 10-view scenes, segmented regions: stacked boxes joined "
                                         "through a view that merged them; orders 60 -> 94 of 102)")


class PipelineConfig(_Section):
    """Pipeline-level choices (supportmap/pipeline.py)."""

    use_given_poses: bool = Field(False, description="take poses.txt as they are instead of registering "
                                  "(off by default so that registration is always exercised and measured)")
    per_view_workers: Literal["serial", "threads", "processes"] = Field(
        "threads", description="how the per-view stage runs its views: threads (numpy and OpenCV release the "
        "GIL; measured fastest by tools/bench_pipeline.py), processes (each worker imports the stages "
        "again, ~1 s CPU), or serial")
    workers: int = Field(2, ge=1, description="threads or processes for the per-view stage, overlays and "
                         "writing (the target machine has 2 cores)")
    prewarm: bool = Field(True, description="`supportmap run`: import the stages on a background thread "
                          "while the views load (their imports cost ~1 CPU s; decoding leaves a core idle)")
    full_optimise_every: int = Field(5, ge=1, description="`run --resume` and `watch` on a grown sequence: "
                                     "the cached poses are kept and only new views are registered, against "
                                     "their registered neighbours; once this many views have been added so "
                                     "since the last full registration, every view is registered again "
                                     "(pairs, pose graph, gravity), which keeps drift out (1 = always)")


class OutputConfig(_Section):
    """What the result folder holds."""

    overlays: bool = True
    report: bool = True
    map: bool = Field(True, description="write the fused map.ply (an empty cloud when off)")
    mesh_voxel_size: float = Field(0.008, gt=0, description="TSDF voxel size of the map.ply mesh, metres: on generated piles (seeds 5000-5002) as accurate as 6 mm at 60% of the cost; held-out seed 6000: median vertex 1.3-1.5 mm from the true surfaces (tools/bench_map.py)")
    mesh_trunc_voxels: float = Field(3.0, gt=0, description="TSDF truncation in voxels (24 mm at 8 mm): above the sensor noise at the pile, below thin props; 3 beat 4 on seeds 5000-5002")
    mesh_max_depth: float = Field(2.5, gt=0, description="the mesh ignores depth readings beyond this, metres: 2.0 m is 0.5 mm better on generated scenes but cuts 46% of the 7-Scenes kitchen's depth, 2.5 m 20%")
    mesh_weight_threshold: float = Field(0.0, ge=0, description="a mesh vertex needs more than this many views: 0 keeps what one view alone sees (99% of the seen true surface within 1 cm, median 1.5 mm; 1: 83%, 0.9 mm)")
    map_points_from: Literal["mesh", "pixels"] = Field(
        "mesh", description="map_points.ply: mesh = the vertices of the map.ply mesh (no second pass over the "
        "pixels; 0.5 CPU s less on 12 7-Scenes frames); pixels = every map_stride-th pixel of every view averaged "
        "in registration.map_voxel_size voxels (registration/tsdf.py's value)")
    map_max_depth: float = Field(4.0, gt=0, description="map_points.ply (map_points_from pixels) ignores depth readings beyond this, metres "
                                 "(registration/fusion.py's value)")
    map_max_points: int = Field(2_000_000, ge=1, description="map_points.ply holds at most this many points "
                                "(registration/fusion.py's value)")
    map_stride: int = Field(3, ge=1, description="use every n-th pixel for map_points.ply: at 1 m a Kinect pixel "
                            "covers ~2 mm, so 3 (~6 mm) with overlapping views about fills the 5 mm voxels of "
                            "registration.map_voxel_size from a ninth of the pixels")
    redwood_log: bool = Field(False, description="also write trajectory.log (Redwood / Open3D camera trajectory) "
                              "beside poses.txt and trajectory_tum.txt")


class VerifyConfig(_Section):
    """The physics check of a reconstruction (multiview/physics.py, docs/physics.md; `supportmap run --verify
    physics`); every field but ``physics`` is a keyword of check_support."""

    physics: bool = Field(False, description="simulate the reconstruction in MuJoCo: confirm, reject or add "
                          "support relations by removal tests and replay (and repair) every order")
    density: float = Field(400.0, gt=0, description="assumed uniform density of every prop, kg/m^3 (the "
                           "generator's default prop; cardboard and wood 300-700)")
    friction: float = Field(1.0, gt=0, description="sliding friction of every contact (the generator's value, "
                            "which keeps leaning books up; paper on wood ~0.4-0.6)")
    settle_seconds: float = Field(1.0, gt=0, description="simulated seconds for the model to come to rest before "
                                  "the tests")
    test_seconds: float = Field(0.6, gt=0, description="simulated seconds after each removal (runs stop early "
                                "once everything is at rest)")
    move_tol: float = Field(0.01, gt=0, description="a prop displaced more than this (metres) moved: the "
                            "generator's ground-truth threshold (truth.py MOVE_TOL)")
    turn_tol_deg: float = Field(5.0, gt=0, description="... or turned more than this (degrees; truth.py TURN_TOL_DEG)")
    max_adjust: float = Field(0.005, ge=0, description="the measurement noise (metres) settling may move a prop "
                              "by; a prop that moves further cannot rest as reconstructed")
    rest_turn_deg: float = Field(10.0, gt=0, description="a prop that turns more than this while settling cannot "
                                 "rest as reconstructed")
    keep_frequency: float = Field(1.0, ge=0, le=1, description="a fused relation inferred by at least this share "
                                  "of the views stays in the graph (untested) even when physics does not see it; "
                                  "1.0 = physics decides alone")
    timestep: float = Field(0.004, gt=0, description="MuJoCo time step, seconds (twice the generator's 2 ms: the same "
                            "verdicts on the tuning scenes at half the cost)")
    robust: bool = Field(True, description="build the model robust to segmentation's errors (points below the "
                         "support level and detached pieces dropped, table fragments static, overlapping hulls cut "
                         "apart); on untuned base scenes (seed 9400) segmented orders picked undisturbed 84.6 -> 89.7%, "
                         "printed (seed 6000) 39.5 -> 39.5% (docs/physics.md); false = the first model")
    resettle: float = Field(0.02, ge=0, description="a prop that cannot rest as reconstructed is lowered/moved by up "
                            "to this (m) to rest before it is held fixed")
    resettle_turn_deg: float = Field(15.0, ge=0, description="... and turned by up to this while re-settling")
    join_fragments: bool = Field(False, description="join props the evidence says are fragments of one object into "
                                 "one rigid body (physics_model.join_fragments; with robust); off: on untuned scenes "
                                 "it picked fewer targets undisturbed (base 9400 89.7 -> 82.1%, printed 6000 "
                                 "39.5 -> 36.8%, docs/physics.md)")


class Config(_Section):
    """The root configuration of a supportmap run."""

    registration: RegistrationConfig = RegistrationConfig()
    segmentation: SegmentationConfig = SegmentationConfig()
    detection: DetectionConfig = DetectionConfig()
    inference: InferenceConfig = InferenceConfig()
    mapping: MappingConfig = MappingConfig()
    fusion: FusionConfig = FusionConfig()
    pipeline: PipelineConfig = PipelineConfig()
    output: OutputConfig = OutputConfig()
    verify: VerifyConfig = VerifyConfig()
    seed: int = Field(0, description="the run's one seed: registration's RANSAC, segmentation, target detection, "
                      "region mapping and the label shuffle of --regions labels all draw from it")

    @model_validator(mode="before")
    @classmethod
    def _one_seed(cls, data):
        """A section's own ``seed`` (older configs) is an error naming the one top-level ``seed`` key."""
        if isinstance(data, dict):
            old = [f"{name}.seed" for name, values in data.items() if isinstance(values, dict) and "seed" in values]
            if old:
                raise ValueError(f"{', '.join(old)}: a run has one seed now, the top-level 'seed:' key; "
                                 "move the value there")
        return data


def load_config(path: str | Path | None = None, **overrides: dict) -> Config:
    """Load a YAML config (missing keys take their defaults); ``overrides`` are section dicts (or top-level scalars)."""
    data: dict = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: config file does not exist")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: must hold a mapping of sections")
    for section, values in overrides.items():
        if isinstance(values, dict):
            current = data.get(section)
            data[section] = {**(current if isinstance(current, dict) else {}), **values}
        else:  # a top-level scalar such as ``seed``
            data[section] = values
    for section, values in list(data.items()):
        if values is None and section in Config.model_fields:
            data[section] = {}  # "registration:" with nothing under it means the defaults
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        where = f"{path}: " if path else ""
        problems = "; ".join((f"{'.'.join(str(p) for p in e['loc'])}: " if e["loc"] else "")
                             + str(e["msg"]).removeprefix("Value error, ") for e in exc.errors())
        raise ConfigError(f"{where}invalid config: {problems}") from None


def dump_config(config: Config, path: str | Path) -> None:
    """Write the resolved config as YAML."""
    Path(path).write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
