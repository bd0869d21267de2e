"""C++ CPU rasteriser backend: JIT build of ``csrc/rasterize.cpp`` (cached) and its ``torch.autograd.Function``.

The extension is compiled at first use with ``torch.utils.cpp_extension.load`` (-O3, OpenMP, -march=native) into
``~/.cache/opengs_fusion/torch_extensions/<key>``; the key hashes the sources, the compiler flags, the CPU flags of
``/proc/cpuinfo``, the torch and Python versions, so a cached binary is never loaded on a CPU it was not built for.
Set ``OGSF_RASTER_TIMING=1`` to print per-stage forward timings (project / sort / bin / raster) to stderr.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from types import ModuleType

import torch

from opengs_fusion import native_build
from opengs_fusion.render.api import Camera, RasterSettings, RenderOutput

_LOG = logging.getLogger(__name__)
_CSRC = Path(__file__).resolve().parent / "csrc"
_SOURCES = ("rasterize.cpp", "raster_math.h", "ssim.h")
_CFLAGS = ["-O3", "-fopenmp", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math"]
_LDFLAGS = ["-fopenmp"]

_lock = threading.Lock()
_module: ModuleType | None = None
_error: str | None = None


def build_key() -> str:
    """Hash of sources + compiler flags + CPU flags + torch/Python versions (16 hex digits)."""
    return native_build.build_key(_CSRC, _SOURCES, _CFLAGS + _LDFLAGS)


def build_dir() -> Path:
    """Cache directory of the compiled extension for this machine."""
    return native_build.cache_root() / build_key()


def load_extension() -> ModuleType:
    """Build (first use) or load the cached extension. Raises RuntimeError with the compiler's reason on failure."""
    global _module, _error
    with _lock:
        if _module is not None:
            return _module
        if _error is not None:
            raise RuntimeError(_error)
        try:
            from torch.utils import cpp_extension

            key = build_key()
            out = build_dir()
            out.mkdir(parents=True, exist_ok=True)
            _module = cpp_extension.load(
                name=f"ogsf_raster_{key}",
                sources=[str(_CSRC / "rasterize.cpp")],
                extra_cflags=list(_CFLAGS),
                extra_ldflags=list(_LDFLAGS),
                extra_include_paths=[str(_CSRC)],
                build_directory=str(out),
                verbose=False,
            )
        except Exception as exc:  # compiler missing, ninja missing, build error
            _error = f"C++ rasteriser build failed: {type(exc).__name__}: {str(exc).strip().splitlines()[-1:]}"
            raise RuntimeError(_error) from exc
        return _module


def is_available() -> bool:
    """True when the extension builds (or is already built) on this machine."""
    try:
        load_extension()
    except RuntimeError:
        return False
    return True


def _camera_args(camera: Camera) -> tuple[list[float], list[float]]:
    K = camera.K.detach().to("cpu", torch.float64)
    T = camera.T_cw.detach().to("cpu", torch.float64)
    intr = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
    return intr, [float(x) for x in T.reshape(-1)]


def _settings_args(s: RasterSettings) -> tuple[list[float], list[float]]:
    params = [s.eps2d, s.alpha_clamp, s.min_alpha, s.t_min, s.extent_sigma, s.near]
    return [float(p) for p in params], [float(b) for b in s.background]


class _RasterizeCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opacities, colors, camera, settings):  # type: ignore[override]
        ext = load_extension()
        intr, view = _camera_args(camera)
        params, bg = _settings_args(settings)
        args = [t.detach().contiguous().float() for t in (means, quats, scales, opacities, colors)]
        planar = settings.depth_mode == "planar"
        outs = ext.forward(*args, intr, view, camera.width, camera.height, params, bg, settings.tile_size, planar)
        color, depth, alpha = outs[0], outs[1], outs[2]
        ctx.save_for_backward(*args, *outs[3:])
        ctx.cfg = (intr, view, camera.width, camera.height, params, bg, settings.tile_size, planar)
        return color, depth, alpha

    @staticmethod
    def backward(ctx, g_color, g_depth, g_alpha):  # type: ignore[override]
        ext = load_extension()
        means, quats, scales, opac, colors, proj, rect, offsets, entries, tfinal, last, order, slope = ctx.saved_tensors
        intr, view, W, H, params, bg, tile, planar = ctx.cfg

        def _g(g: torch.Tensor | None, shape: tuple[int, ...]) -> torch.Tensor:
            return torch.zeros(shape) if g is None else g.detach().contiguous().float()

        grads = ext.backward(
            _g(g_color, (H, W, 3)), _g(g_depth, (H, W)), _g(g_alpha, (H, W)),
            means, quats, scales, opac, colors, intr, view, W, H, params, bg, tile,
            proj, rect, offsets, entries, tfinal, last, order, planar, slope,
        )  # fmt: skip
        return (*grads, None, None)


def render_cpp(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    camera: Camera,
    settings: RasterSettings,
) -> RenderOutput:
    """Render with the C++ kernel (inputs already validated, CPU). See ``opengs_fusion.render.api``."""
    color, depth, alpha = _RasterizeCpp.apply(means, quats, scales, opacities, colors, camera, settings)
    return RenderOutput(color=color, depth=depth, alpha=alpha)
