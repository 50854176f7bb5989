"""The RMP core: RMP-algebra*, RMP-tree*, task maps, GDS leaves and weight functions.

Batch-first torch throughout; see :mod:`policies.rmp.algebra` for the equations.
"""

from policies.rmp.algebra import NaturalRMP, PullbackTerm, pullback, pushforward, resolve
from policies.rmp.errors import (
    AuxKeyError,
    GainError,
    MissingAuxError,
    RMPError,
    ShapeError,
    TreeStructureError,
    UnknownAuxError,
    WeightTypeError,
)
from policies.rmp.leaves import (
    CollisionAvoidance,
    Damper,
    FunctionalGDSLeaf,
    GDSLeaf,
    GoalAttractor,
    IdentityMetric,
    JointLimit,
    Leaf,
)
from policies.rmp.maps import (
    AffineMap,
    AutodiffMap,
    IdentityMap,
    JointLimitMap,
    SphereDistanceMap,
    TaskMap,
    TranslationMap,
)
from policies.rmp.tree import Edge, Node, NodeOutput, RMPOutput, RMPTree
from policies.rmp.weights import (
    ConstantWeight,
    Features,
    FunctionWeight,
    MLPWeight,
    ModuleWeight,
    Weight,
    as_weight,
)

__all__ = [
    "AffineMap",
    "AutodiffMap",
    "AuxKeyError",
    "CollisionAvoidance",
    "ConstantWeight",
    "Damper",
    "Edge",
    "Features",
    "FunctionWeight",
    "FunctionalGDSLeaf",
    "GDSLeaf",
    "GainError",
    "GoalAttractor",
    "IdentityMap",
    "IdentityMetric",
    "JointLimit",
    "JointLimitMap",
    "Leaf",
    "MLPWeight",
    "MissingAuxError",
    "ModuleWeight",
    "NaturalRMP",
    "Node",
    "NodeOutput",
    "PullbackTerm",
    "RMPError",
    "RMPOutput",
    "RMPTree",
    "ShapeError",
    "SphereDistanceMap",
    "TaskMap",
    "TranslationMap",
    "TreeStructureError",
    "UnknownAuxError",
    "Weight",
    "WeightTypeError",
    "as_weight",
    "pullback",
    "pushforward",
    "resolve",
]
