"""Synthetic KITTI tracking sequences (the embedded default)."""

FORMAT_VERSION = 2
"""Version of what the generator writes; raised whenever the same seed would give other files. Version 2 (since
2026-12-16) draws KITTI's class mix (far fewer pedestrians than version 1) and keeps every road user clear of the
ego car (version 1 put some lead-convoy cars on it, around the sensors)."""
