"""Robot models of the policies layer: :mod:`policies.robots.panda` (Franka Emika Panda kinematics)."""
