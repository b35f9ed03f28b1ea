"""sct_core: Sample, Crop, Track."""
