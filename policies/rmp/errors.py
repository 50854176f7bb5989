"""Exceptions of the RMP core.

Every error the core raises on bad input is an :class:`RMPError`. The subclasses also derive from
the matching builtin (``ValueError`` or ``TypeError``) so generic handlers keep working. Messages
name the node or component involved and say how to fix the problem.
"""

from __future__ import annotations

__all__ = [
    "AuxKeyError",
    "GainError",
    "MissingAuxError",
    "RMPError",
    "ShapeError",
    "TreeStructureError",
    "UnknownAuxError",
    "WeightTypeError",
]


class RMPError(Exception):
    """Base class of every exception raised by :mod:`policies.rmp`."""


class ShapeError(RMPError, ValueError):
    """A tensor or a declared dimension has the wrong shape."""


class GainError(RMPError, ValueError):
    """A gain, metric scale or weight is negative, non-finite or otherwise out of its range."""


class AuxKeyError(RMPError, ValueError):
    """The auxiliary task state does not match what the tree declares."""


class MissingAuxError(AuxKeyError):
    """A component needs an auxiliary key that the tree does not declare or that was not given."""


class UnknownAuxError(AuxKeyError):
    """An auxiliary key was given that the tree does not declare."""


class TreeStructureError(RMPError, ValueError):
    """The RMP-tree* is malformed: duplicate names, empty nodes, or dimensions that do not chain."""


class WeightTypeError(RMPError, TypeError):
    """An edge weight is neither ``None``, a number, a callable nor a :class:`Weight`."""
