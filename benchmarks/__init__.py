"""The rmp-envs benchmark protocol: datasets, training, evaluation, metrics, leaderboard, plots."""
