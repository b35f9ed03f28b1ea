"""``python -m sct_core``: the same as ``sct-core``."""

from sct_core.cli import entrypoint

entrypoint()
