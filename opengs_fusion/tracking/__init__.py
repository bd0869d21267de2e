"""Camera tracking: frame-to-model registration against the map, trajectories and their evaluation."""
