"""Public rasteriser entry point: input validation and backend dispatch (semantics in ``api.py``).

Reading of the extent rule shared by the cpp and torch backends and the float64 test reference: a Gaussian covers
pixel p iff the Mahalanobis distance of p's centre from the 2D mean is <= k, i.e. d^T Sigma'^-1 d <= k^2 with
k = min(extent_sigma, sqrt(2 ln(opacity / min_alpha))); tiles are only an acceleration (a Gaussian is binned into
every tile overlapping the exact bounding box of that ellipse). No clamping of x/z, y/z before forming J.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from opengs_fusion.render import cpp_backend, gsplat_backend
from opengs_fusion.render.api import Camera, GaussianInputs, RasterSettings, RenderOutput
from opengs_fusion.render.torch_backend import render_torch

_LOG = logging.getLogger(__name__)
BACKENDS = ("auto", "cpp", "torch", "gsplat")
_warned_fallback = False


def available_backends() -> list[str]:
    """Backends usable on this machine, in preference order for CPU: ``cpp`` (if it builds), ``torch``, then
    ``gsplat`` (CUDA + gsplat installed). The first call may compile the C++ extension."""
    out = []
    if cpp_backend.is_available():
        out.append("cpp")
    out.append("torch")
    if gsplat_backend.is_available():
        out.append("gsplat")
    return out


def camera_from(K: np.ndarray, T_wc: np.ndarray, width: int, height: int) -> Camera:
    """Build a Camera from intrinsics K [3, 3] (px) and a camera-to-world pose T_wc [4, 4] (metres, OpenCV axes).

    Stores T_cw = inverse(T_wc) (rigid inverse, float64 -> float32 tensors).
    """
    K = np.asarray(K, dtype=np.float64)
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if T_wc.shape != (4, 4):
        raise ValueError(f"T_wc must have shape (4, 4), got {T_wc.shape}")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"width and height must be positive, got {width}x{height}")
    R, t = T_wc[:3, :3], T_wc[:3, 3]
    T_cw = np.eye(4)
    T_cw[:3, :3] = R.T
    T_cw[:3, 3] = -R.T @ t
    return Camera(
        K=torch.from_numpy(K).float(), T_cw=torch.from_numpy(T_cw).float(), width=int(width), height=int(height)
    )


def _check(name: str, t: object, shape: tuple[int, ...], n: int | None) -> int:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {t.dtype}")
    ok = t.dim() == len(shape) and all(s < 0 or t.shape[i] == s for i, s in enumerate(shape))
    if ok and n is not None and t.shape[0] != n:
        ok = False
    if not ok:
        want = "x".join("N" if s < 0 else str(s) for s in shape)
        raise ValueError(f"{name} must have shape [{want}] (N={n}), got {list(t.shape)}")
    return int(t.shape[0]) if t.dim() else 0


def _validate(g: GaussianInputs, camera: Camera) -> None:
    n = _check("means", g.means, (-1, 3), None)
    _check("quats", g.quats, (-1, 4), n)
    _check("scales", g.scales, (-1, 3), n)
    _check("opacities", g.opacities, (-1,), n)
    _check("colors", g.colors, (-1, 3), n)
    devs = {t.device for t in g}
    if len(devs) > 1:
        raise ValueError(f"means, quats, scales, opacities, colors must be on one device, got {sorted(map(str, devs))}")
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a Camera, got {type(camera).__name__}")
    if not isinstance(camera.K, torch.Tensor) or tuple(camera.K.shape) != (3, 3):
        raise ValueError(f"camera.K must be a [3, 3] tensor, got {getattr(camera.K, 'shape', type(camera.K))}")
    if not isinstance(camera.T_cw, torch.Tensor) or tuple(camera.T_cw.shape) != (4, 4):
        raise ValueError(f"camera.T_cw must be a [4, 4] tensor, got {getattr(camera.T_cw, 'shape', type(camera.T_cw))}")
    if int(camera.width) <= 0 or int(camera.height) <= 0:
        raise ValueError(f"camera.width/height must be positive, got {camera.width}x{camera.height}")


def resolve_backend(backend: str, device: torch.device) -> str:
    """The concrete backend ``render`` will use for tensors on ``device``."""
    global _warned_fallback
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend != "auto":
        return backend
    if device.type == "cuda":
        return "gsplat" if gsplat_backend.is_available() else "torch"
    if cpp_backend.is_available():
        return "cpp"
    if not _warned_fallback:
        _warned_fallback = True
        _LOG.warning("C++ rasteriser unavailable, falling back to the (slow) torch backend")
    return "torch"


def render(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    camera: Camera,
    settings: RasterSettings | None = None,
    backend: str = "auto",
) -> RenderOutput:
    """Render N 3D Gaussians into colour, depth and alpha images (differentiable w.r.t. all Gaussian inputs).

    Args:
        means, quats, scales, opacities, colors: the N Gaussians, world frame (shapes, units and conventions in
            ``api.GaussianInputs``: float32 [N, 3] centres in metres, [N, 4] (w, x, y, z) quaternions, [N, 3]
            standard deviations in metres, [N] opacities in (0, 1), [N, 3] RGB colours).
        camera: pinhole Camera (K in px, T_cw world-to-camera, width x height).
        settings: RasterSettings (defaults: 3DGS values).
        backend: "auto" | "cpp" | "torch" | "gsplat" (see ``api.py``).

    Returns:
        RenderOutput: color [H, W, 3], depth [H, W] (metres, alpha-blended, not normalised), alpha [H, W].

    Raises:
        ValueError: bad shapes / dtypes / devices (names the argument) or an unknown backend.
        RuntimeError: an explicitly requested backend that cannot run here.
    """
    settings = settings or RasterSettings()
    g = GaussianInputs(means, quats, scales, opacities, colors)
    _validate(g, camera)
    name = resolve_backend(backend, means.device)
    if name == "gsplat":
        from opengs_fusion.render.gsplat_backend import render_gsplat

        return render_gsplat(g, camera, settings)
    if name == "cpp":
        if means.device.type != "cpu":
            raise ValueError(f"backend 'cpp' needs CPU tensors, means is on {means.device}")
        cpp_backend.load_extension()  # RuntimeError with the build failure if it cannot be built
        return cpp_backend.render_cpp(g, camera, settings)
    return render_torch(g, camera, settings)
