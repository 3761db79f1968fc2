"""Kinect v1 depth-noise model applied to a clean rendered depth image.

Sources: K. Khoshelham and S. O. Elberink, "Accuracy and resolution of Kinect
depth data for indoor mapping applications", Sensors 12(2), 2012 (depth from
disparity z = f b / d, quantised to 1/8 pixel, so the depth step and the random
error grow with z^2); C. V. Nguyen, S. Izadi and D. Lovell, "Modeling Kinect
sensor noise for improved 3D reconstruction and tracking", 3DIMPVT 2012 (axial
noise sigma_z = 0.0012 + 0.0019 (z - 0.4)^2 m for surfaces facing the sensor,
growing near grazing angles; no readings at depth discontinuities and on dark
or specular surfaces, and where the projector, 7.5 cm beside the IR camera, casts a
shadow behind a nearer object). Range limits follow the Kinect v1 data sheet (0.5-4.5 m).
"""

from __future__ import annotations

import cv2
import numpy as np

IR_FOCAL = 580.0  # pixels, Kinect v1 IR camera (Khoshelham & Elberink 2012)
BASELINE = 0.075  # metres, IR projector to camera (Khoshelham & Elberink 2012)
SUBPIXEL = 8.0  # disparity is reported in 1/8 pixel steps (Khoshelham & Elberink 2012)


def axial_sigma(z: np.ndarray, cos_view: np.ndarray) -> np.ndarray:
    """Nguyen et al. (2012) axial noise in metres, with their grazing-angle growth theta^2 / (pi/2 - theta)^2."""
    theta = np.arccos(np.clip(cos_view, 1e-3, 1.0))
    grazing = 0.0001 * theta ** 2 / np.maximum(np.pi / 2 - theta, 1e-2) ** 2 / np.maximum(z, 1e-3)
    return 0.0012 + 0.0019 * (z - 0.4) ** 2 + np.minimum(grazing, 0.02)


def kinect_noise(depth: np.ndarray, cos_view: np.ndarray, color: np.ndarray, specular: np.ndarray,
                 rng: np.random.Generator, shadow: np.ndarray | None = None, *, z_min: float = 0.5, z_max: float = 4.5,
                 edge_jump: float = 0.04, edge_drop: float = 0.6, dark_level: float = 0.08,
                 dark_drop: float = 0.5, specular_cos: float = 0.97, grazing_cos: float = 0.12) -> np.ndarray:
    """Noisy float32 depth (metres, 0 = no reading) from clean z-depth, per Khoshelham & Elberink and Nguyen et al."""
    z = depth.astype(np.float64)
    valid = z > 0
    # Gaussian axial noise (Nguyen et al. 2012), then disparity quantisation (Khoshelham & Elberink 2012)
    zn = z + rng.standard_normal(z.shape, dtype=np.float32) * axial_sigma(z, cos_view)
    disparity = IR_FOCAL * BASELINE / np.maximum(zn, 1e-3)
    zq = IR_FOCAL * BASELINE / (np.round(disparity * SUBPIXEL) / SUBPIXEL)
    drop = ~valid | (z < z_min) | (z > z_max) | (cos_view < grazing_cos)
    # depth discontinuities: the projected pattern is lost on the far side of an edge
    zmax = cv2.dilate(z.astype(np.float32), np.ones((3, 3), np.uint8))
    zmin = cv2.erode(np.where(valid, z, 1e3).astype(np.float32), np.ones((3, 3), np.uint8))
    edge = ((zmax - zmin) > edge_jump * np.maximum(z, 1.0)) & valid
    edge = cv2.dilate(edge.astype(np.uint8), np.ones((2, 2), np.uint8)).astype(bool)
    u = rng.random(z.shape, dtype=np.float32)
    drop |= edge & (u < edge_drop)
    # dark surfaces absorb the infrared pattern; specular ones reflect it away near normal incidence
    lum = color.mean(axis=2) if color.ndim == 3 else color
    drop |= (lum < dark_level) & (u < dark_drop)
    drop |= specular & (cos_view > specular_cos)
    if shadow is not None:  # surfaces the projector cannot see (the Kinect's "shadow" beside near objects)
        drop |= shadow
    return np.where(drop, 0.0, zq).astype(np.float32)


def color_noise(color: np.ndarray, rng: np.random.Generator, sigma: float = 2.0) -> np.ndarray:
    """RGB uint8 from float colour 0..1 with Gaussian sensor noise of ``sigma`` grey levels."""
    img = color * np.float32(255.0) + np.float32(sigma) * rng.standard_normal(color.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
