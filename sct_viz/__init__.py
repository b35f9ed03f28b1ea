"""sct_viz."""

from pathlib import Path

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "assets" / "sct_tiny.pt"
"""The trained detector shipped with the project (assets/README.md), used when no checkpoint is given."""
