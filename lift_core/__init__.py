"""LiftImage3D algorithms: pure Python, numpy and torch; nothing here imports Prefect, tasks or flows."""

__version__ = "0.1.0"
