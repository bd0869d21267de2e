"""OpenGS-Fusion: online open-vocabulary dense mapping (TSDF + language voxels + 3D Gaussians).

Flow: ``datasets`` (frames) -> ``map`` / ``mapping`` (the hybrid map and its owner) -> ``query`` (objects) ->
``edit`` -> the viewer in the separate ``app`` package. This package never imports viser.
"""

__version__ = "0.1.0"
