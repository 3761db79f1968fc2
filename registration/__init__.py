"""supportmap.registration stage: views into one gravity-aligned frame, and the fused map."""

from supportmap.registration.fusion import fuse_map
from supportmap.registration.gravity import estimate_gravity
from supportmap.registration.pairwise import PairReport, register_pair
from supportmap.registration.sequence import BACKENDS, RegistrationResult, register_sequence

__all__ = ["BACKENDS", "PairReport", "RegistrationResult", "estimate_gravity", "fuse_map", "register_pair",
           "register_sequence"]
