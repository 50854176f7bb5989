"""The RMP core: RMP-algebra*, RMP-tree*, stacked node groups, task maps, GDS leaves, weights.

A tree takes and returns batch-first tensors; inside, every value keeps the batch axis last
(``(n, B)`` states, ``(n, n, B)`` matrices: ``docs/design/core-layout.md``). See
:mod:`policies.rmp.algebra` for the equations and :mod:`policies.rmp.groups` for stacked groups
of N identical children (``Node.add_group``).
"""

from policies.rmp.algebra import NaturalRMP, PullbackTerm, pullback, pushforward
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
from policies.rmp.group_pullback import pullback_group
from policies.rmp.group_weights import (
    ConstantGroupWeight,
    CopyWeights,
    GroupWeight,
    SharedWeight,
    StackedMLPWeight,
    as_group_weight,
    stacked_mlp,
)
from policies.rmp.groups import CopyMaps, Group, GroupMap, PerCopyMap, expand_rows, split_rows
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
from policies.rmp.resolve import resolve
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
    "ConstantGroupWeight",
    "ConstantWeight",
    "CopyMaps",
    "CopyWeights",
    "Damper",
    "Edge",
    "Features",
    "FunctionWeight",
    "FunctionalGDSLeaf",
    "GDSLeaf",
    "GainError",
    "GoalAttractor",
    "Group",
    "GroupMap",
    "GroupWeight",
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
    "PerCopyMap",
    "PullbackTerm",
    "RMPError",
    "RMPOutput",
    "RMPTree",
    "ShapeError",
    "SharedWeight",
    "SphereDistanceMap",
    "StackedMLPWeight",
    "TaskMap",
    "TranslationMap",
    "TreeStructureError",
    "UnknownAuxError",
    "Weight",
    "WeightTypeError",
    "as_group_weight",
    "as_weight",
    "expand_rows",
    "pullback",
    "pullback_group",
    "pushforward",
    "resolve",
    "split_rows",
    "stacked_mlp",
]
