"""Differentiable Gaussian rasterisation (C++ CPU kernel, pure PyTorch, gsplat on CUDA)."""

from opengs_fusion.render.api import Camera, GaussianInputs, RasterSettings, RenderOutput
from opengs_fusion.render.rasterize import available_backends, camera_from, render

__all__ = ["Camera", "GaussianInputs", "RasterSettings", "RenderOutput", "available_backends", "camera_from", "render"]
