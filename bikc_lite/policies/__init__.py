"""BiKC and its baselines behind one policy interface (paper Sec. 4, Sec. 5, Appendix B).

- :mod:`~bikc_lite.policies.encoders`: the observation spec (task + mode -> dimensions) and encoders;
- :mod:`~bikc_lite.policies.predictor`: the keypose predictor g_w(o, k_j) -> k_{j+1};
- :mod:`~bikc_lite.policies.generator`: the trajectory generator pi_theta(a | o[, k]);
- :mod:`~bikc_lite.policies.objectives`: consistency training / DDPM, the generator's loss and sampler;
- :mod:`~bikc_lite.policies.policy`: :class:`Policy` (closed loop, online keypose update), checkpoints;
- :mod:`~bikc_lite.policies.registry`: the policy kinds and :func:`build_policy`.
"""

from ..aloha import check_choice
from .encoders import OBS_MODES, ObservationEncoder, ObsSpec, obs_keys_for, obs_spec, resize_images
from .generator import TrajectoryGenerator, build_generator
from .objectives import ConsistencyObjective, DiffusionObjective
from .policy import (CHECKPOINT_FORMAT, KEYPOSE_JOINTS, KeyposeEvent, Policy, check_keypose_joints, check_smoothing,
                     default_device, load_policy,
                     read_checkpoint_meta, smooth_chunk)
from .predictor import DecoderLayer, KeyposePredictor
from .registry import KINDS, POLICY_KINDS, PolicyKind, build_networks, build_policy, policy_kinds, register_kind

__all__ = [
    "CHECKPOINT_FORMAT", "KINDS", "policy_kinds", "register_kind", "OBS_MODES", "POLICY_KINDS", "ConsistencyObjective", "DecoderLayer",
    "DiffusionObjective", "KeyposeEvent", "KeyposePredictor", "ObsSpec", "ObservationEncoder", "Policy",
    "PolicyKind", "TrajectoryGenerator", "build_generator", "build_networks", "build_policy", "check_choice",
    "check_keypose_joints", "check_smoothing", "default_device", "KEYPOSE_JOINTS",
    "load_policy", "obs_keys_for", "obs_spec", "read_checkpoint_meta", "resize_images", "smooth_chunk",
]
