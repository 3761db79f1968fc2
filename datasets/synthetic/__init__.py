"""Physics-based synthetic clutter scenes (MuJoCo + Open3D ray casting) with physics ground truth."""

from supportmap.datasets.synthetic.handbuilt import HAND_BUILT
from supportmap.datasets.synthetic.replay import ReplayResult, replay_order
from supportmap.datasets.synthetic.truth import UnstableSceneError
from supportmap.datasets.synthetic.writer import generate_dataset, generate_sequence, hand_built, scene_seed

__all__ = [
    "HAND_BUILT",
    "ReplayResult",
    "UnstableSceneError",
    "generate_dataset",
    "generate_sequence",
    "hand_built",
    "replay_order",
    "scene_seed",
]
