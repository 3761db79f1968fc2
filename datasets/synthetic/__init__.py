"""Physics-based synthetic clutter scenes (MuJoCo + Open3D ray casting) with physics ground truth.

    from supportmap.datasets.synthetic import generate_sequence, hand_built, replay_order
    scene = generate_sequence(Path("out/s0"), seed=0, n_views=10)     # one native scene folder
    stack = hand_built("stack3", Path("out/stack3"))                   # known support, see handbuilt.py
    replay_order(scene, target=12, order=[14, 13]).damaged             # [] when the order is safe

Modules: bodies (plain data), layout (room and arrangements), handbuilt (scenes with known
answers), physics (MuJoCo), truth (support from removal), render (ray casting), textures,
noise (Kinect v1 depth model), writer (native folders, datasets), replay (order replay).
"""

from supportmap.datasets.synthetic.handbuilt import HAND_BUILT
from supportmap.datasets.synthetic.layout import ARRANGEMENTS
from supportmap.datasets.synthetic.replay import ReplayResult, replay_order
from supportmap.datasets.synthetic.truth import UnstableSceneError
from supportmap.datasets.synthetic.writer import generate_dataset, generate_sequence, hand_built, scene_seed

__all__ = [
    "ARRANGEMENTS",
    "HAND_BUILT",
    "ReplayResult",
    "UnstableSceneError",
    "generate_dataset",
    "generate_sequence",
    "hand_built",
    "replay_order",
    "scene_seed",
]
