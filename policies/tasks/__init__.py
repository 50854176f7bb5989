"""The tasks of the policies layer: each task's trees, expert and learner weights, obs adapter.

:mod:`policies.tasks.point2d` (2d1level, 2d2level) and :mod:`policies.tasks.franka`
(FrankaObstacle); :mod:`policies.registry` registers them by env id.
"""
