"""Procedural surface textures: colour blobs, stripes and printed-looking labels, so SIFT finds features."""

from __future__ import annotations

import cv2
import numpy as np

from supportmap.datasets.synthetic.bodies import Body

TEXTURE_SIZE = 256  # texels per side; with 1.5 mm texels a prop texture repeats every 38 cm


def make_texture(body: Body, size: int = TEXTURE_SIZE) -> np.ndarray:
    """A size x size x 3 float32 RGB texture (0..1) for ``body``, deterministic in ``body.seed``."""
    rng = np.random.default_rng(body.seed)
    base = np.asarray(body.color, dtype=np.float32)
    # low-frequency blobs around the base colour
    # low-frequency blobs (mostly brightness, a little hue) and fine grain around the base colour
    chroma = 0.2 if body.cls == "prop" else 0.05
    blobs = rng.normal(0.0, 1.0, (12, 12, 1)) + chroma * rng.normal(0.0, 1.0, (12, 12, 3))
    blobs = cv2.resize(blobs.astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
    fine = cv2.resize(rng.normal(0.0, 1.0, (48, 48)).astype(np.float32), (size, size), interpolation=cv2.INTER_LINEAR)
    tex = base[None, None, :] * (1.0 + 0.15 * blobs) + 0.05 * fine[..., None]
    if body.cls in ("floor", "structure"):
        # wood planks / plaster: stripes along one axis and faint tiles
        stripes = 0.08 * np.sin(np.arange(size, dtype=np.float32) * (2 * np.pi / rng.uniform(24, 48)))
        tex += stripes[None, :, None]
        tex[:: size // 4, :, :] *= 0.7
        tex[:, :: size // 4, :] *= 0.7
    else:
        period = float(rng.uniform(10, 30))
        phase = np.sin(np.arange(size, dtype=np.float32) * (2 * np.pi / period))
        band = slice(int(rng.integers(0, size // 2)), None)
        tex[band] *= (0.85 + 0.15 * (phase[None, :, None] > 0))[: tex[band].shape[0]]
        img = np.zeros((size, size, 3), np.uint8)
        for _ in range(int(rng.integers(3, 7))):
            c = tuple(int(v) for v in rng.integers(0, 256, 3))
            if rng.random() < 0.5:
                cv2.circle(img, tuple(int(v) for v in rng.integers(0, size, 2)), int(rng.integers(6, 28)), c, -1)
            else:
                p = rng.integers(0, size, 2)
                cv2.rectangle(img, tuple(int(v) for v in p), tuple(int(v) for v in p + rng.integers(8, 40, 2)), c, -1)
        mask = img.any(axis=2)
        tex[mask] = 0.55 * tex[mask] + 0.45 * (img[mask].astype(np.float32) / 255.0)
        text = body.text
        ink = (1.0, 1.0, 1.0) if base.mean() < 0.5 else (0.05, 0.05, 0.08)
        txt = np.zeros((size, size), np.uint8)
        for row in range(3 if text else 0):
            y = int(40 + row * 80 + rng.integers(-8, 8))
            cv2.putText(txt, text, (int(rng.integers(4, 40)), y), cv2.FONT_HERSHEY_SIMPLEX,
                        float(rng.uniform(0.8, 1.4)), 255, 2, cv2.LINE_AA)
        alpha = (txt.astype(np.float32) / 255.0)[..., None]
        tex = tex * (1 - alpha) + np.asarray(ink, np.float32) * alpha
    return np.clip(tex, 0.0, 1.0).astype(np.float32)
