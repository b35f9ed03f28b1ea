"""sct_viz."""
