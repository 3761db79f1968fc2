"""The scenes the benchmarks and the trainer run on: a folder of native scenes, or scenes generated for the run.

Imported by the scripts beside it (``python tools/<script>.py`` puts this folder on the path).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path


def add_scene_arguments(ap: argparse.ArgumentParser, seed: int, views: int, generate: int = 0,
                        frontal: bool = False, data: str = "folder of native scene folders",
                        seed_help: str = "generator seed", views_help: str = "generated scenes: views per scene") -> None:
    """The options naming the scenes: ``--data``, ``--generate``, ``--seed``, ``--views`` (and ``--frontal``)."""
    ap.add_argument("--data", type=Path, help=data)
    ap.add_argument("--generate", type=int, default=generate,
                    help="generate this many scenes" + (" instead of --data" if not generate else
                                                        " when --data is not given"))
    ap.add_argument("--seed", type=int, default=seed, help=seed_help)
    if frontal:
        ap.add_argument("--frontal", action="store_true", help="generated scenes: one frontal view each")
    ap.add_argument("--views", type=int, default=views, help=views_help)


def scene_root(args: argparse.Namespace, prefix: str) -> Path | None:
    """``args.data``, or a new temporary folder of ``args.generate`` generated scenes when that is asked for."""
    if not args.generate:
        return args.data
    from supportmap.datasets.synthetic import generate_dataset

    root = Path(tempfile.mkdtemp(prefix=prefix))
    generate_dataset(root, args.generate, args.views, args.seed, frontal=getattr(args, "frontal", False), workers=1)
    return root


def scene_dirs(root: Path) -> list[Path]:
    """Scene folders under ``root`` (folders holding camera.json), sorted."""
    return sorted(p.parent for p in Path(root).glob("*/camera.json"))


def keyword_settings(items: list[str]) -> dict:
    """``KEY=VALUE`` options (``--set``) as keyword arguments: a value is read as JSON (``chroma=0``,
    ``x=true``), else as a word (``True``/``False`` in any case, anything else a string: ``method=sift``)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = {"true": True, "false": False}.get(value.lower(), value)
    return out
