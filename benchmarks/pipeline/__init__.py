"""The pipeline: suite runner, one cell, execution backends, data generation, evaluation, files."""
