"""Structure classes floor / structure / furniture / prop (thesis 3.1.3, 3.3.3): logistic regression.

The model ships as ``models/structure.npz`` (coef, intercept, mean, scale, classes),
trained by `supportmap train` and evaluated here in numpy; no pickle.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from supportmap.datasets.errors import DataFormatError, NotBuiltError
from supportmap.datasets.types import StructureClass
from supportmap.inference.features import PAIR_FEATURES
from supportmap.inference.regions import Region

MODELS = Path(__file__).resolve().parent / "models"
CLASSES = (StructureClass.FLOOR, StructureClass.STRUCTURE, StructureClass.FURNITURE, StructureClass.PROP)

STRUCTURE_FEATURES = (
    "height", "bottom", "top", "extent_major", "extent_minor", "extent_vertical", "log_footprint",
    "normal_z", "planarity", "log_pixels", "image_row", "image_col", "touches_border", "radius",
    "camera_distance", "bottom_rank", "top_rank",
)


# the input features each kind of model is trained on (stored in the model as "features")
MODEL_FEATURES = {"structure": STRUCTURE_FEATURES, "support_mlp": PAIR_FEATURES}


def region_features(regions: dict[int, Region]) -> tuple[list[int], np.ndarray]:
    """Structure-class features f_st of every region (rows in ``ids`` order, STRUCTURE_FEATURES columns)."""
    ids = sorted(regions)
    if not ids:
        return ids, np.zeros((0, len(STRUCTURE_FEATURES)))
    rs = [regions[i] for i in ids]
    bottoms = np.array([r.z_min - r.ground_z for r in rs])
    tops = np.array([r.z_max - r.ground_z for r in rs])
    # rank of the bottom / top among the view's regions, 0 = lowest, 1 = highest
    n = max(len(rs) - 1, 1)
    bottom_rank = np.argsort(np.argsort(bottoms, kind="stable"), kind="stable") / n
    top_rank = np.argsort(np.argsort(tops, kind="stable"), kind="stable") / n
    rows = []
    for k, r in enumerate(rs):
        h, w = r.image_shape if r.image_shape != (0, 0) else (480, 640)
        rows.append([
            r.height, bottoms[k], tops[k], r.extent[0], r.extent[1], r.extent[2],
            np.log(max(r.extent[0] * r.extent[1], 1e-4)), abs(r.normal[2]), r.planarity,
            np.log(max(r.n_pixels, 1) / (h * w)), r.image_centroid[0], r.image_centroid[1],
            float(r.touches_border), r.radius, float(np.linalg.norm(r.centroid[:2] - r.camera[:2])),
            bottom_rank[k], top_rank[k],
        ])
    return ids, np.asarray(rows, float)


@lru_cache(maxsize=8)
def _load(path: str) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def load_model(name: str, path: str | Path | None = None) -> dict[str, np.ndarray]:
    """A shipped model (``models/<name>.npz``) or the one at ``path``, as a dict of arrays, its input
    features checked against the ones this version computes (``check_model_features``)."""
    p = Path(path) if path is not None else MODELS / f"{name}.npz"
    if not p.is_file():
        raise NotBuiltError(f"{p}: model not found; train it with `supportmap train --data DIR --out {p.parent}`")
    model = _load(str(p))
    if name in MODEL_FEATURES:
        check_model_features(model, MODEL_FEATURES[name], p)
    return model


def check_model_features(model: dict, expected: tuple[str, ...], path: str | Path) -> None:
    """DataFormatError naming ``path`` unless the model reads the features ``expected``, in that order.

    The model's stored names ("features") decide; a model that stores none is accepted when it has as
    many inputs as there are names (the width of its "mean").
    """
    if "features" in model:
        names = tuple(str(n) for n in np.asarray(model["features"]).tolist())
        if names == tuple(expected):
            return
        missing = [n for n in expected if n not in names]
        unknown = [n for n in names if n not in expected]
        what = (f"it lacks {missing}" if missing else "") + ("; " if missing and unknown else "") + \
            (f"it has {unknown}, which this version does not compute" if unknown else "")
        if not what:
            k = next(i for i, (x, y) in enumerate(zip(names, expected)) if x != y)
            what = f"its column {k} is {names[k]!r} where this version has {expected[k]!r}"
        raise DataFormatError(path, f"the model's input features differ from this version's: {what}; "
                                    "retrain it with `supportmap train`")
    width = np.asarray(model["mean"]).shape[-1] if "mean" in model else None
    if width is not None and width != len(expected):
        raise DataFormatError(path, f"the model stores no feature names and reads {width} features where this "
                                    f"version computes {len(expected)}; retrain it with `supportmap train`")


def structure_probabilities(regions: dict[int, Region], model: dict | None = None) -> tuple[list[int], np.ndarray]:
    """P(M_i = class) for every region (columns in CLASSES order): the softmax of the logistic model,
    with a floor the view gives no evidence of a room for turned into furniture (``floor_without_room``)."""
    model = load_model("structure") if model is None else model
    ids, x = region_features(regions)
    if not ids:
        return ids, np.zeros((0, len(CLASSES)))
    z = ((x - model["mean"]) / model["scale"]) @ model["coef"].T + model["intercept"]
    z -= z.max(axis=1, keepdims=True)
    p = np.exp(z)
    p /= p.sum(axis=1, keepdims=True)
    # the model's class order may differ from CLASSES; a class it never saw gets probability 0
    names = [str(c) for c in model["classes"]]
    out = np.zeros((len(ids), len(CLASSES)))
    for k, c in enumerate(CLASSES):
        if c.value in names:
            out[:, k] = p[:, names.index(c.value)]
    fl, fu = CLASSES.index(StructureClass.FLOOR), CLASSES.index(StructureClass.FURNITURE)
    for k in floor_without_room(regions, [i for i, row in zip(ids, out) if row.argmax() == fl]):
        row = ids.index(k)
        out[row, fu] += out[row, fl]
        out[row, fl] = 0.0
    return ids, out


# a floor is seen from 1-2 m above it (standing or robot height; generated scenes 1.27-1.38 m, NYU v2 about
# 1.5 m); a table top from 0.4-0.8 m (OSD 0.59 m, generated tables 0.55-0.66 m)
FLOOR_CAMERA_HEIGHT = (1.0, 2.0)
# a wall standing on the floor rises at least this far above it within the view (generated walls: 0.84-1.27 m)
WALL_RISE = 0.5


def floor_without_room(regions: dict[int, Region], floors: list[int]) -> list[int]:
    """The regions of ``floors`` (classed floor) that the view shows no room around: a table is furniture
    whether or not a floor is in view.

    A floor region keeps its class when it is the lowest large horizontal surface of the view and either
    the camera is FLOOR_CAMERA_HEIGHT above it or a wall (a structure-like vertical region, WALL_RISE
    tall) stands on it. Otherwise it is the lowest support surface under the props, furniture: a table
    top filling a view with no room in it (OSD) looked like a floor to the model trained on rooms.
    """
    out = []
    flat = {i: r for i, r in regions.items() if len(r.points) and abs(r.normal[2]) > 0.9 and r.extent[2] < 0.1
            and r.extent[0] * r.extent[1] > 0.25}
    for i in floors:
        r = regions[i]
        if not len(r.points):
            continue
        z = float(np.median(r.points[:, 2]))
        lower = any(j != i and float(np.median(q.points[:, 2])) < z - 0.1 for j, q in flat.items())
        cam = float(r.camera[2]) - z
        wall = any(j != i and q.extent[2] >= WALL_RISE and q.extent[2] > 2 * q.extent[1]
                   and abs(q.z_min - z) < 0.15 and q.z_max - z >= WALL_RISE for j, q in regions.items())
        if lower or not (FLOOR_CAMERA_HEIGHT[0] <= cam <= FLOOR_CAMERA_HEIGHT[1] or wall):
            out.append(i)
    return out


def classify_structure(regions: dict[int, Region], model: dict | None = None) -> dict[int, StructureClass]:
    """Structure class of every region: the most probable class of the logistic model."""
    ids, p = structure_probabilities(regions, model)
    return {i: CLASSES[int(k)] for i, k in zip(ids, p.argmax(axis=1))}


def train_structure(x: np.ndarray, y: list[str] | np.ndarray, *, seed: int = 0,
                    c: float = 10.0) -> dict[str, np.ndarray]:
    """Fit the multinomial logistic regression on features ``x`` and class names ``y`` (deterministic).

    c: inverse L2 strength; 10 keeps the rare classes (floor, structure) separable.
    """
    from sklearn.linear_model import LogisticRegression

    x = np.asarray(x, float)
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale[scale < 1e-9] = 1.0
    clf = LogisticRegression(C=c, max_iter=5000, random_state=seed)
    clf.fit((x - mean) / scale, np.asarray(y))
    coef, intercept = clf.coef_, clf.intercept_
    if len(clf.classes_) == 2:  # binary fits return one row; expand to two softmax rows
        coef = np.vstack([-coef / 2, coef / 2])
        intercept = np.array([-intercept[0] / 2, intercept[0] / 2])
    return {"coef": coef, "intercept": intercept, "mean": mean, "scale": scale,
            "classes": np.asarray([str(k) for k in clf.classes_]),
            "features": np.asarray(STRUCTURE_FEATURES)}
