"""The viser application (the only place that imports viser)."""
