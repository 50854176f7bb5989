"""Every bad input raises the package's exception class with a message that names the culprit."""

from __future__ import annotations

import re

import pytest
import torch

from policies.rmp import (
    AuxKeyError,
    CollisionAvoidance,
    ConstantWeight,
    Damper,
    Features,
    FunctionWeight,
    GainError,
    GoalAttractor,
    IdentityMap,
    IdentityMetric,
    MissingAuxError,
    MLPWeight,
    Node,
    RMPError,
    RMPTree,
    ShapeError,
    SphereDistanceMap,
    TranslationMap,
    TreeStructureError,
    UnknownAuxError,
)

torch.set_num_threads(1)


def raises(cls, fragment):
    return pytest.raises(cls, match=re.escape(fragment))


def test_error_hierarchy():
    for cls in (
        ShapeError,
        GainError,
        AuxKeyError,
        MissingAuxError,
        UnknownAuxError,
        TreeStructureError,
    ):
        assert issubclass(cls, RMPError) and issubclass(cls, ValueError)
    assert issubclass(MissingAuxError, AuxKeyError) and issubclass(UnknownAuxError, AuxKeyError)


@pytest.mark.parametrize(
    ("make", "cls", "fragment"),
    [
        (
            lambda: GoalAttractor(2, gain=-1),
            GainError,
            "GoalAttractor: gain must be finite and > 0, got -1.0",
        ),
        (
            lambda: GoalAttractor(2, gain=float("nan")),
            GainError,
            "GoalAttractor: gain must be finite and > 0",
        ),
        (
            lambda: GoalAttractor(2, eta=-0.1),
            GainError,
            "GoalAttractor: eta must be finite and >= 0, got -0.1",
        ),
        (
            lambda: GoalAttractor(2, w_u=0.5, w_l=1.0),
            GainError,
            "GoalAttractor: w_u must be >= w_l, got w_u=0.5 < w_l=1.0",
        ),
        (
            lambda: CollisionAvoidance(epsilon=0),
            GainError,
            "CollisionAvoidance: epsilon must be finite and > 0, got 0.0",
        ),
        (
            lambda: CollisionAvoidance(alpha=-1),
            GainError,
            "CollisionAvoidance: alpha must be finite and >= 0, got -1.0",
        ),
        (lambda: Damper(2, gain=-1), GainError, "Damper: gain must be finite and >= 0, got -1.0"),
        (
            lambda: IdentityMetric(2, scale=0),
            GainError,
            "IdentityMetric: scale must be finite and > 0, got 0.0",
        ),
        (
            lambda: ConstantWeight(-1),
            GainError,
            "ConstantWeight: value must be finite and >= 0, got -1.0",
        ),
        (
            lambda: ConstantWeight(float("inf")),
            GainError,
            "ConstantWeight: value must be finite and >= 0, got inf",
        ),
        (
            lambda: MLPWeight(Features(2), floor=0),
            GainError,
            "MLPWeight: floor must be finite and > 0, got 0",
        ),
        (
            lambda: SphereDistanceMap(2, center=[0, 0], radius=-1.0),
            GainError,
            "SphereDistanceMap: radius must be > 0, got -1.0",
        ),
        (lambda: Node("a", 0), ShapeError, "node 'a': dim must be a positive int, got 0"),
        (lambda: GoalAttractor(0), ShapeError, "GoalAttractor: dim must be a positive int, got 0"),
        (
            lambda: Node("a", 3, GoalAttractor(2)),
            ShapeError,
            "node 'a': leaf GoalAttractor(dim=2) has dim 2 but the node has dim 3",
        ),
        (
            lambda: Node("", 2),
            TreeStructureError,
            "node name must be a non-empty str, got ''",
        ),
        (
            lambda: Features(2, aux_keys=["goal"]),
            ShapeError,
            "Features: give aux_sizes for ['goal'] (flattened sizes)",
        ),
    ],
)
def test_construction_errors(make, cls, fragment):
    with raises(cls, fragment):
        make()


def test_map_dimension_mismatch_names_both_nodes():
    root = Node("root", 2)
    with raises(
        ShapeError,
        "edge 'root' -> 'child': IdentityMap(in_dim=3, out_dim=3) takes dim 3 but node 'root' has dim 2",
    ):
        root.add(Node("child", 3, Damper(3)), IdentityMap(3))
    with raises(
        ShapeError,
        "edge 'root' -> 'child': TranslationMap(in_dim=2, out_dim=2) gives dim 2 but node 'child' has dim 3",
    ):
        root.add(Node("child", 3, Damper(3)), TranslationMap(2, "goal"))
    with raises(
        ShapeError, "edge 'root' -> 'child': the weight takes dim 3 but node 'root' has dim 2"
    ):
        root.add(Node("child", 2, Damper(2)), IdentityMap(2), weight=MLPWeight(Features(3)))


def test_tree_structure_errors():
    root = Node("root", 2)
    leaf = root.add(Node("a", 2, Damper(2)), IdentityMap(2))
    with raises(
        TreeStructureError,
        "node 'a' is a leaf node; put its RMP on a child with IdentityMap instead",
    ):
        leaf.add(Node("b", 2, Damper(2)), IdentityMap(2))
    root.add(Node("a", 2, Damper(2)), IdentityMap(2))
    with raises(TreeStructureError, "node name 'a' is used twice; names must be unique"):
        RMPTree(root)
    root2 = Node("root", 2)
    root2.add(Node("empty", 2), IdentityMap(2))
    with raises(
        TreeStructureError,
        "node 'empty' has neither a leaf RMP nor children; give it one or remove it",
    ):
        RMPTree(root2)


def test_missing_aux_key_at_construction_names_node_and_key():
    root = Node("root", 2)
    root.add(Node("att", 2, GoalAttractor(2)), TranslationMap(2, "goal"))
    with raises(
        MissingAuxError,
        "node 'att': its task map reads aux key 'goal', which the tree does not declare; add it to aux_spec (declared: [])",
    ):
        RMPTree(root)
    root = Node("root", 2)
    w = MLPWeight(Features(2, distances=[("center", "radius", None)]))
    root.add(Node("d", 2, Damper(2)), IdentityMap(2), weight=w)
    with raises(MissingAuxError, "node 'd': its weight reads aux key 'radius'"):
        RMPTree(root, {"center": (2,)})


def _goal_tree():
    root = Node("root", 2)
    root.add(Node("att", 2, GoalAttractor(2)), TranslationMap(2, "goal"))
    root.add(Node("id", 2, IdentityMetric(2)), IdentityMap(2))
    return RMPTree(root, {"goal": (2,)})


def test_evaluation_input_errors():
    tree = _goal_tree()
    q, qd, goal = torch.zeros(4, 2), torch.ones(4, 2), torch.ones(4, 2)
    tree(q, qd, {"goal": goal})  # fine
    with raises(MissingAuxError, "aux is missing keys ['goal']; the tree needs ['goal']"):
        tree(q, qd, {})
    with raises(UnknownAuxError, "aux has unknown keys ['obstacle']; the tree takes ['goal']"):
        tree(q, qd, {"goal": goal, "obstacle": goal})
    with raises(ShapeError, "aux['goal'] must have shape (4, 2), got (4, 3)"):
        tree(q, qd, {"goal": torch.ones(4, 3)})
    with raises(ShapeError, "aux['goal'] must have shape (4, 2), got (2,)"):
        tree(q, qd, {"goal": torch.ones(2)})
    with raises(ShapeError, "q must have shape (B, 2), got (4, 3)"):
        tree(torch.zeros(4, 3), torch.zeros(4, 3), {"goal": goal})
    with raises(ShapeError, "q must have shape (B, 2), got (2,)"):
        tree(torch.zeros(2), torch.zeros(2), {"goal": goal})
    with raises(ShapeError, "qd must have the shape of q (4, 2), got (3, 2)"):
        tree(q, torch.zeros(3, 2), {"goal": goal})


def test_function_weight_negative_raises_at_evaluation():
    def neg(x, aux):
        return x[:, 0] - 10.0

    root = Node("root", 2)
    root.add(Node("d", 2, Damper(2)), IdentityMap(2), weight=FunctionWeight(neg, name="neg"))
    root.add(Node("id", 2, IdentityMetric(2)), IdentityMap(2))
    tree = RMPTree(root)
    tree(torch.full((2, 2), 11.0), torch.zeros(2, 2))  # positive there: fine
    with raises(GainError, "FunctionWeight 'neg': weight must be >= 0, got min -10"):
        tree(torch.zeros(2, 2), torch.zeros(2, 2))
