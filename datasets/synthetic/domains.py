"""Named domains of the generator and the leave-one-domain-out protocol.

A domain changes one thing perception is sensitive to and leaves the rest as the base scenes have it:

    base      today's scenes: one hue per prop with blobs and labels, overhead light without shadows,
              the thesis' arrangements, 10 views evenly spaced on a circle, Kinect v1 depth
    printed   appearance: multi-coloured printed faces (blocks, stripes, text, logos, photographs),
              dark, glossy and uniform grey props; light direction and strength drawn per scene; shadows
    geometry  shape: touching neighbours of the same size and colour, thin flat items (books,
              magazines, plates) on the table and on each other, tight piles of identical boxes
    sparse    capture: 3-8 views 30-120 degrees apart on part of a circle, uneven spacing, each view at
              its own height and distance, hand-held jitter and roll, tilted 20-60 degrees down (OSD)
    stereo    sensor: active stereo depth (848x480, disparity noise growing with depth squared,
              1/32 px disparity steps, edge fattening, holes on low texture and in the second camera's
              occlusion, an invalid band on the left) beside the base's Kinect v1
    mixed     a random non-empty combination of printed, geometry, sparse and stereo, drawn per scene
    scanned   shape: real scanned object meshes (robosuite's textured can, bottle, cereal box, lemon,
              milk bottle and bread roll) at plausible sizes, on boxes, in rows, in baskets, leaning
              (needs ``pip install --no-deps 'robosuite==1.5.2'``; never drawn by mixed)

Several names combine (``--domain printed,sparse``: printed props captured sparsely); ``base`` alone
is the default and writes byte for byte what the generator wrote before domains existed (its
simulation.json has no "domain" key; every other scene's simulation.json records the domain and the
values drawn for it under "domain").

Leave-one-domain-out protocol (later work tunes thresholds and trains models with it):

- Tuning data: for every domain except the held-out one, the dataset seed ``domain_seed(d, "tune")``
  (5000 + 100 k for the k-th domain of TUNABLE). Reporting data: the held-out domain at
  ``domain_seed(d, "report")`` (6000 + 100 k). ``leave_one_domain_out(d)`` returns both lists.
- "mixed" is never tuned on; it is reported on as the unseen combination of everything.
- Dataset seeds 5000-6999 are reserved for this protocol. The README's older figures (seeds 0, 100,
  200, 2027, 3031) are base-domain scenes and keep their meaning.
- Never choose a threshold on a reporting seed; real frames (../shared/data) have the last word.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from supportmap.datasets.errors import SupportMapError

DOMAINS: dict[str, str] = {
    "base": "today's scenes: one hue per prop, overhead light, thesis arrangements, 10 views on a circle, Kinect v1",
    "printed": "appearance: multi-coloured printed faces, photos, text, logos; dark, glossy and grey props; "
               "light direction and strength per scene; cast shadows",
    "geometry": "shape: touching same-size same-colour neighbours, thin books/magazines/plates on the table and "
                "on each other, tight piles of identical boxes",
    "sparse": "capture: 3-8 views 30-120 deg apart on part of a circle, uneven heights and distances, hand-held "
              "jitter, tilted 20-60 deg down",
    "stereo": "sensor: active stereo depth at 848x480, disparity noise growing with depth squared, edge "
              "fattening, holes on low texture and in the second camera's occlusion",
    "mixed": "a random non-empty combination of printed, geometry, sparse and stereo, drawn per scene",
    "scanned": "shape: real scanned object meshes (robosuite 1.5.2's can, bottle, cereal box, lemon, milk "
               "bottle, bread roll) textured by their UV maps, on boxes, in rows, in baskets, leaning",
}
MIXED_ASPECTS = ("printed", "geometry", "sparse", "stereo")  # what mixed draws from (unchanged since it existed)
ASPECTS = (*MIXED_ASPECTS, "scanned")  # the domains that each change one thing
TUNABLE = MIXED_ASPECTS  # domains data may be tuned on by default (mixed is reporting only; scanned has its own seeds)
SEED_ORDER = (*MIXED_ASPECTS, "mixed", "base", "scanned")  # k of the dataset seeds 5000/6000 + 100 k
TUNE_SEED0, REPORT_SEED0, SEED_STEP = 5000, 6000, 100
MIXED_STREAM = 4243  # seed-stream tag of the per-scene draw of "mixed"


@dataclass(frozen=True)
class Domain:
    """The aspects a scene is generated with (all False = base) and the names asked for."""

    names: tuple[str, ...] = ("base",)
    printed: bool = False
    geometry: bool = False
    sparse: bool = False
    stereo: bool = False
    scanned: bool = False

    @property
    def is_base(self) -> bool:
        """True when nothing differs from the base scenes."""
        return not (self.printed or self.geometry or self.sparse or self.stereo or self.scanned)

    @property
    def aspects(self) -> list[str]:
        """The aspect domains in effect, in ASPECTS order."""
        return [a for a in ASPECTS if getattr(self, a)]

    def record(self) -> dict:
        """The start of the simulation.json "domain" object (the writer adds the values drawn)."""
        return {"names": list(self.names), "aspects": self.aspects}


BASE = Domain()


def parse_domains(names: str | Iterable[str] | None) -> tuple[str, ...]:
    """'printed,sparse' or ['printed', 'sparse'] -> ('printed', 'sparse'); None or '' -> ('base',)."""
    if names is None:
        return ("base",)
    items = [names] if isinstance(names, str) else list(names)
    out: list[str] = []
    for item in items:
        for name in str(item).replace(" ", "").split(","):
            if not name:
                continue
            if name not in DOMAINS:
                raise SupportMapError(f"unknown domain {name!r} (known: {', '.join(DOMAINS)})")
            if name not in out:
                out.append(name)
    if len(out) > 1 and "base" in out:
        out.remove("base")
    return tuple(out) or ("base",)


def resolve_domain(names: str | Iterable[str] | None, seed: int) -> Domain:
    """The Domain of the scene with ``seed``: the named aspects, plus the per-scene draw of "mixed"."""
    parsed = parse_domains(names)
    on = {a: a in parsed for a in ASPECTS}
    if "mixed" in parsed:
        rng = np.random.default_rng([seed, MIXED_STREAM])
        draw = rng.random(len(MIXED_ASPECTS)) < 0.5
        if not draw.any():
            draw[int(rng.integers(len(MIXED_ASPECTS)))] = True
        for a, d in zip(MIXED_ASPECTS, draw):
            on[a] = on[a] or bool(d)
    return Domain(parsed, **on)


def domain_seed(domain: str, split: str) -> int:
    """The dataset seed of ``domain``'s tuning ("tune") or reporting ("report") scenes."""
    order = list(SEED_ORDER)
    if domain not in order:
        raise SupportMapError(f"unknown domain {domain!r} (known: {', '.join(DOMAINS)})")
    if split not in ("tune", "report"):
        raise SupportMapError(f"split must be 'tune' or 'report', got {split!r}")
    if split == "tune" and domain == "mixed":
        raise SupportMapError("the mixed domain is for reporting only")
    return (TUNE_SEED0 if split == "tune" else REPORT_SEED0) + SEED_STEP * order.index(domain)


def leave_one_domain_out(held_out: str) -> dict[str, list[tuple[str, int]]]:
    """{"tune": [(domain, dataset seed)...], "report": [(held_out, seed)]} with ``held_out`` left out of tuning."""
    if held_out not in DOMAINS or held_out == "base":
        raise SupportMapError(f"held-out domain must be one of {', '.join(d for d in DOMAINS if d != 'base')}")
    tune = [(d, domain_seed(d, "tune")) for d in TUNABLE if d != held_out]
    return {"tune": tune, "report": [(held_out, domain_seed(held_out, "report"))]}
