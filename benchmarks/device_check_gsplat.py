"""Device check (GPU session): gsplat (CUDA) vs the C++ CPU kernel on one mid-size scene.

Builds the benchmark room scene (default 100k Gaussians, 640x480), renders it with ``backend="gsplat"`` on CUDA and
``backend="cpp"`` on the CPU, and prints ONE JSON line: max / mean abs difference of colour, depth and alpha,
cosine similarity of every parameter gradient (loss = sum of colour + 0.1 depth + alpha), and the median
forward / forward+backward times of each backend. Differences are expected to be small but non-zero (see
``opengs_fusion/render/gsplat_backend.py``: gsplat's extent test); exits 2 with a JSON ``{"error": ...}`` line
when CUDA or gsplat is missing. The same figures for ``RasterSettings(depth_mode="planar")`` (gsplat: extra feature
channels) carry a ``planar_`` prefix, plus ``planar_vs_center_max_abs_depth_{gsplat,cpp}`` (how much the mode
changes the depth: must be far above the planar gsplat-vs-cpp depth difference).

Usage: python benchmarks/device_check_gsplat.py [--n 100000] [--width 640] [--height 480] [--repeats 5]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_rasterizer import camera, room_scene  # noqa: E402

from opengs_fusion.render import RasterSettings, render  # noqa: E402
from opengs_fusion.render.gsplat_backend import is_available as gsplat_available  # noqa: E402

NAMES = ("means", "quats", "scales", "opacities", "colors")


def run(params: list[torch.Tensor], cam, backend: str, repeats: int, sync,
        settings: RasterSettings | None = None) -> tuple[dict, list[torch.Tensor], dict]:  # fmt: skip
    settings = settings or RasterSettings()

    def fwd_bwd() -> tuple[object, list[torch.Tensor]]:
        ps = [p.clone().requires_grad_() for p in params]
        out = render(*ps, cam, settings, backend=backend)
        (out.color.sum() + 0.1 * out.depth.sum() + out.alpha.sum()).backward()
        return out, [p.grad if p.grad is not None else torch.zeros_like(p) for p in ps]

    def fwd() -> None:
        with torch.no_grad():
            render(*params, cam, settings, backend=backend)

    times = {}
    for name, fn in (("fwd_ms", fwd), ("fwd_bwd_ms", fwd_bwd)):
        fn()
        sync()
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            sync()
            ts.append((time.perf_counter() - t0) * 1e3)
        times[name] = round(sorted(ts)[len(ts) // 2], 3)
    out, grads = fwd_bwd()
    imgs = {k: getattr(out, k).detach().float().cpu() for k in ("color", "depth", "alpha")}
    return times, [g.detach().float().cpu() for g in grads], imgs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="CPU threads for the C++ kernel (0: torch default)")
    args = ap.parse_args()
    if not gsplat_available():
        print(json.dumps({"error": "CUDA or gsplat unavailable", "cuda": torch.cuda.is_available()}))
        return 2
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    import gsplat

    params, _ = room_scene(args.n)
    cam = camera(args.width, args.height)
    cuda_params = [p.cuda() for p in params]
    res: dict[str, object] = {
        "n": args.n,
        "width": args.width,
        "height": args.height,
        "gsplat_version": getattr(gsplat, "__version__", "?"),
        "gpu": torch.cuda.get_device_name(0),
        "cpu_threads": torch.get_num_threads(),
    }
    depths = {}
    for mode, pre in (("center", ""), ("planar", "planar_")):
        st = RasterSettings(depth_mode=mode)
        t_g, g_g, im_g = run(cuda_params, cam, "gsplat", args.repeats, torch.cuda.synchronize, st)
        t_c, g_c, im_c = run(params, cam, "cpp", args.repeats, lambda: None, st)
        depths[mode] = (im_g["depth"], im_c["depth"])
        for k in ("color", "depth", "alpha"):
            d = (im_g[k] - im_c[k]).abs()
            res[f"{pre}max_abs_diff_{k}"] = float(d.max())
            res[f"{pre}mean_abs_diff_{k}"] = float(d.mean())
        for name, a, b in zip(NAMES, g_g, g_c):
            a, b = a.double().reshape(-1), b.double().reshape(-1)
            den = float(a.norm() * b.norm())
            res[f"{pre}grad_cosine_{name}"] = float(a @ b) / den if den > 0 else None
            res[f"{pre}grad_rel_norm_{name}"] = float(a.norm() / b.norm()) if float(b.norm()) > 0 else None
        for k, v in t_g.items():
            res[f"{pre}gsplat_{k}"] = v
        for k, v in t_c.items():
            res[f"{pre}cpp_{k}"] = v
    for i, b in enumerate(("gsplat", "cpp")):
        res[f"planar_vs_center_max_abs_depth_{b}"] = float((depths["planar"][i] - depths["center"][i]).abs().max())
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
