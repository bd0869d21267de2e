"""C++ CPU rasteriser backend: JIT build of ``csrc/rasterize.cpp`` (cached) and its ``torch.autograd.Function``.

The extension is compiled at first use by the shared JIT loader (opengs_fusion/native_build.py; -O3, OpenMP,
-march=native) into ``~/.cache/opengs_fusion/torch_extensions/<key>``; the key hashes the sources, the compiler
flags, the CPU flags of ``/proc/cpuinfo``, the torch and Python versions, so a cached binary is never loaded on a CPU
it was not built for.
Set ``OGSF_RASTER_TIMING=1`` to print per-stage forward timings (project / sort / bin / raster) to stderr.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

import torch

from opengs_fusion import native_build
from opengs_fusion.render.api import Camera, GaussianInputs, RasterSettings, RenderOutput

EXTENSION = native_build.JitExtension(
    label="C++ rasteriser",
    module_name="ogsf_raster",
    dir_prefix="",
    csrc=Path(__file__).resolve().parent / "csrc",
    sources=("rasterize.cpp", "raster_math.h", "ssim.h"),
    cflags=("-O3", "-fopenmp", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math"),
    ldflags=("-fopenmp",),
    include_csrc=True,
)
"""The rasteriser kernel's loader (cache folder ``<key>``; also serves the fused SSIM / loss of mapping/losses.py)."""


def load_extension() -> ModuleType:
    """The rasteriser (and fused loss) kernel module, built at first use. RuntimeError with the compiler's reason."""
    return EXTENSION.load()


def is_available() -> bool:
    """True when the rasteriser extension builds (or is already built) on this machine."""
    return EXTENSION.is_available()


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


def render_cpp(g: GaussianInputs, camera: Camera, settings: RasterSettings) -> RenderOutput:
    """Render with the C++ kernel (inputs already validated, CPU). See ``opengs_fusion.render.api``."""
    color, depth, alpha = _RasterizeCpp.apply(*g, camera, settings)
    return RenderOutput(color=color, depth=depth, alpha=alpha)
