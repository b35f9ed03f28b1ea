"""Synthetic KITTI tracking sequences (the embedded default)."""

FORMAT_VERSION = 2
"""Version of what the generator writes; raised whenever the same seed would give other files. Version 2 (since
2026-12-16) draws KITTI's class mix: far fewer pedestrians than version 1, the same vehicles and cyclists."""
