"""Physics-based synthetic clutter scenes (MuJoCo + Open3D ray casting) with physics ground truth.

    from supportmap.datasets.synthetic import generate_sequence, hand_built, replay_order
    scene = generate_sequence(Path("out/s0"), seed=0, n_views=10)     # one native scene folder
    stack = hand_built("stack3", Path("out/stack3"))                   # known support, see handbuilt.py
    replay_order(scene, target=12, order=[14, 13]).damaged             # [] when the order is safe
    generate_sequence(Path("out/p0"), seed=0, domain="printed,sparse")  # a named domain (DOMAINS)

Domains (domains.py): ``base`` (the default, the scenes as they always were), ``printed``
(appearance), ``geometry`` (shape), ``sparse`` (capture), ``stereo`` (sensor), ``mixed`` (a random
combination of those four per scene) and ``scanned`` (robosuite's textured scanned meshes as props;
``pip install --no-deps 'robosuite==1.5.2'``); the domain is recorded under "domain" in simulation.json
(absent = base).
Leave-one-domain-out: ``leave_one_domain_out("printed")`` gives the (domain, dataset seed) pairs to
tune on (the other domains, seeds 5000 + 100 k) and to report on (the held-out one, 6000 + 100 k);
"mixed" is for reporting only, and no threshold is ever chosen on a reporting seed (docs/domains.md).

Modules: bodies (plain data), layout (room and arrangements), handbuilt (scenes with known
answers), physics (MuJoCo), truth (support from removal), render (ray casting), textures,
noise (Kinect v1 and active stereo depth models), writer (native folders, datasets), replay (order
replay), domains (names, protocol), appearance (printed domain), piles (geometry domain), capture
(sparse domain), scanned (scanned domain: meshes, UV textures, arrangements).
"""

from supportmap.datasets.synthetic.domains import (
    DOMAINS, Domain, domain_seed, leave_one_domain_out, parse_domains, resolve_domain,
)
from supportmap.datasets.synthetic.handbuilt import HAND_BUILT
from supportmap.datasets.synthetic.layout import ARRANGEMENTS
from supportmap.datasets.synthetic.replay import ReplayResult, replay_order
from supportmap.datasets.synthetic.truth import UnstableSceneError
from supportmap.datasets.synthetic.writer import generate_dataset, generate_sequence, hand_built, scene_seed

__all__ = [
    "ARRANGEMENTS",
    "DOMAINS",
    "Domain",
    "HAND_BUILT",
    "ReplayResult",
    "UnstableSceneError",
    "domain_seed",
    "generate_dataset",
    "generate_sequence",
    "hand_built",
    "leave_one_domain_out",
    "parse_domains",
    "replay_order",
    "resolve_domain",
    "scene_seed",
]
