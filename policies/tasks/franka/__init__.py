"""The Franka obstacle task of the policies layer: its RMP-tree*, weights, adapter and policies.

:func:`franka_policy` builds the expert, the RMPfusion learner and RMPflow;
:mod:`~policies.tasks.franka.tree` documents the tree.
"""

from __future__ import annotations

from policies.tasks.franka.adapter import OBS_DIMS, OBS_KEYS, aux_spec, obs_adapter, obs_dims
from policies.tasks.franka.cylinders import CYLINDER_FILLET, cylinder_distance
from policies.tasks.franka.expert import ControlPointProximityWeights, CylinderProximityWeight
from policies.tasks.franka.learner import ControlPointMLPWeights, CylinderFeatures
from policies.tasks.franka.maps import (
    N_CONTROL_POINTS,
    CylinderGroupMap,
    FloorGroupMap,
    JointLimitGroupMap,
    PandaPointMap,
    PandaPointsGroupMap,
    SharedPandaFK,
)
from policies.tasks.franka.policy import INDUCTOR_OPTIONS, franka_policy
from policies.tasks.franka.tree import EXPERT_LEAVES, FrankaTree, build_tree, stack_cp_weights
from policies.tasks.franka.weights import ControlPointCoreWeights, ControlPointWeights

__all__ = [
    "CYLINDER_FILLET",
    "EXPERT_LEAVES",
    "INDUCTOR_OPTIONS",
    "N_CONTROL_POINTS",
    "OBS_DIMS",
    "OBS_KEYS",
    "ControlPointCoreWeights",
    "ControlPointMLPWeights",
    "ControlPointProximityWeights",
    "ControlPointWeights",
    "CylinderFeatures",
    "CylinderGroupMap",
    "CylinderProximityWeight",
    "FloorGroupMap",
    "FrankaTree",
    "JointLimitGroupMap",
    "PandaPointMap",
    "PandaPointsGroupMap",
    "SharedPandaFK",
    "aux_spec",
    "build_tree",
    "cylinder_distance",
    "franka_policy",
    "obs_adapter",
    "obs_dims",
    "stack_cp_weights",
]
