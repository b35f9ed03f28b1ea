"""Synthetic KITTI tracking sequences (the embedded default)."""

FORMAT_VERSION = 3
"""Version of what the generator writes; raised whenever the same seed would give other files. Version 2 (since
2026-12-16) draws KITTI's class mix (far fewer pedestrians than version 1) and keeps every road user clear of the
ego car (version 1 put some lead-convoy cars on it, around the sensors). Version 3 (since 2026-12-18) makes the
training split 0000-0009 three times as long (0.3 of KITTI's lengths instead of 0.1) with cyclists drawn per 8 s
of driving; the test split 0010-0011 is byte-identical to version 2's."""
