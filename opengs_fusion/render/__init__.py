"""Differentiable Gaussian rasterisation (C++ CPU kernel, pure PyTorch, gsplat on CUDA)."""
