"""Rasteriser benchmark: C++ CPU kernel vs pure-torch backend, forward and forward+backward.

Scene: N Gaussians on the walls, floor and a few boxes of a 6 x 3 x 5 m room-like volume in front of the camera
(scales 1-5 cm, opacities 0.3-1.0), pinhole camera with a 60 degree horizontal field of view.
Timings: median of ``--repeats`` runs after one warm-up, torch.set_num_threads(2); ``*_cpu_ms`` is the process CPU
time of the same calls (summed over threads), a figure less sensitive to other load on shared cores.
Peak memory: peak RSS delta (psutil, sampled by a background thread every 2 ms) over the first forward+backward of
each backend (later calls reuse freed memory, so sizes after the first can read ~0).
Torch runs once (after one warm-up) at 300k Gaussians.
``cpp_planar_*`` keys: the C++ kernel with ``RasterSettings(depth_mode="planar")`` (per-pixel planar depth), same
scene and protocol (no peak-memory figure).
The last printed line is one JSON object.

Usage: .venv/bin/python benchmarks/bench_rasterizer.py [--repeats 3] [--quick]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import psutil  # noqa: E402
import torch  # noqa: E402

from opengs_fusion.render import Camera, RasterSettings, render  # noqa: E402


def room_scene(n: int, seed: int = 0) -> tuple[list[torch.Tensor], torch.Tensor]:
    """N Gaussians on room surfaces (world = camera frame at the origin looking +z). Returns params, T_cw [4, 4]."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 2, generator=g)
    which = torch.randint(0, 6, (n,), generator=g)
    x = (u[:, 0] - 0.5) * 6.0
    y = (u[:, 1] - 0.5) * 3.0
    zb = 1.0 + u[:, 1] * 5.0
    pts = torch.stack([x, y, torch.full_like(x, 6.0)], -1)  # back wall
    pts = torch.where((which == 1)[:, None], torch.stack([torch.full_like(x, -3.0), y, zb], -1), pts)
    pts = torch.where((which == 2)[:, None], torch.stack([torch.full_like(x, 3.0), y, zb], -1), pts)
    pts = torch.where((which == 3)[:, None], torch.stack([x, torch.full_like(x, 1.5), 1.0 + u[:, 0] * 5.0], -1), pts)
    box = torch.stack([(u[:, 0] - 0.5) * 1.5, 0.3 + u[:, 1] * 1.2, 2.5 + torch.rand(n, generator=g) * 1.5], -1)
    pts = torch.where((which >= 4)[:, None], box, pts)
    pts = pts + 0.01 * torch.randn(n, 3, generator=g)
    quats = torch.randn(n, 4, generator=g)
    scales = 0.01 + 0.04 * torch.rand(n, 3, generator=g)
    opac = 0.3 + 0.7 * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    return [pts, quats, scales, opac, colors], torch.eye(4)


def camera(width: int, height: int) -> Camera:
    f = 0.5 * width / math.tan(math.radians(30.0))
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    return Camera(K=K, T_cw=torch.eye(4), width=width, height=height)


class PeakRSS:
    """Peak resident-set-size increase (MB) while the context is active, sampled every 2 ms."""

    def __enter__(self) -> PeakRSS:
        self.proc = psutil.Process()
        self.base = self.proc.memory_info().rss
        self.peak = self.base
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(0.002)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, self.proc.memory_info().rss)
        self.mb = (self.peak - self.base) / 2**20


def time_backend(params: list[torch.Tensor], cam: Camera, backend: str, repeats: int,
                 settings: RasterSettings | None = None) -> dict[str, float]:  # fmt: skip
    st = settings or RasterSettings()

    def fwd() -> None:
        with torch.no_grad():
            render(*params, cam, st, backend=backend)

    def fwd_bwd() -> None:
        ps = [p.clone().requires_grad_() for p in params]
        out = render(*ps, cam, st, backend=backend)
        loss = out.color.sum() + 0.1 * out.depth.sum() + out.alpha.sum()
        loss.backward()

    res: dict[str, float] = {}
    with PeakRSS() as m:  # first call: fresh allocations
        fwd_bwd()
    res["peak_rss_mb"] = m.mb
    for name, fn in (("fwd", fwd), ("fwd_bwd", fwd_bwd)):
        fn()  # warm-up
        ts, cs = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            ts.append((time.perf_counter() - t0) * 1e3)
            cs.append((time.process_time() - c0) * 1e3)
        res[f"{name}_ms"] = sorted(ts)[len(ts) // 2]
        res[f"{name}_cpu_ms"] = sorted(cs)[len(cs) // 2]
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="only 100k @ 320x240")
    args = ap.parse_args()
    torch.set_num_threads(2)
    sizes = [(100_000, 320, 240)] if args.quick else [
        (n, w, h) for n in (20_000, 100_000, 300_000) for (w, h) in ((320, 240), (640, 480))
    ]  # fmt: skip
    summary: dict[str, object] = {"threads": torch.get_num_threads()}
    for n, w, h in sizes:
        params, _ = room_scene(n)
        cam = camera(w, h)
        tag = f"{n // 1000}k_{w}x{h}"
        rc = time_backend(params, cam, "cpp", args.repeats)
        summary[f"cpp_fwd_ms_{tag}"] = round(rc["fwd_ms"], 2)
        summary[f"cpp_fwd_bwd_ms_{tag}"] = round(rc["fwd_bwd_ms"], 2)
        summary[f"cpp_peak_rss_mb_{tag}"] = round(rc["peak_rss_mb"], 1)
        summary[f"cpp_fwd_bwd_cpu_ms_{tag}"] = round(rc["fwd_bwd_cpu_ms"], 2)
        print(f"cpp   {tag}: {rc}", flush=True)
        rp = time_backend(params, cam, "cpp", args.repeats, RasterSettings(depth_mode="planar"))
        summary[f"cpp_planar_fwd_ms_{tag}"] = round(rp["fwd_ms"], 2)
        summary[f"cpp_planar_fwd_bwd_ms_{tag}"] = round(rp["fwd_bwd_ms"], 2)
        summary[f"cpp_planar_fwd_bwd_cpu_ms_{tag}"] = round(rp["fwd_bwd_cpu_ms"], 2)
        print(f"cpp planar {tag}: {rp}", flush=True)
        if n >= 300_000 and w >= 640:
            summary[f"torch_skipped_{tag}"] = "skipped: exceeds the ~60 s budget of this benchmark"
            continue
        rt = time_backend(params, cam, "torch", 1 if n >= 300_000 else max(1, min(args.repeats, 2)))
        summary[f"torch_fwd_ms_{tag}"] = round(rt["fwd_ms"], 2)
        summary[f"torch_fwd_bwd_ms_{tag}"] = round(rt["fwd_bwd_ms"], 2)
        summary[f"torch_peak_rss_mb_{tag}"] = round(rt["peak_rss_mb"], 1)
        summary[f"torch_fwd_bwd_cpu_ms_{tag}"] = round(rt["fwd_bwd_cpu_ms"], 2)
        summary[f"speedup_fwd_{tag}"] = round(rt["fwd_ms"] / rc["fwd_ms"], 1)
        summary[f"speedup_{tag}"] = round(rt["fwd_bwd_ms"] / rc["fwd_bwd_ms"], 1)
        print(f"torch {tag}: {rt}", flush=True)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
