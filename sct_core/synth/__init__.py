"""Synthetic KITTI tracking sequences (the embedded default)."""
