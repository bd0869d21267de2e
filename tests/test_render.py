"""Rasteriser backends against the float64 dense reference (tests/render_reference.py) and against each other."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest
import torch
from render_reference import assert_close_reference, relative_error, render_reference

from opengs_fusion.render import (
    Camera,
    GaussianInputs,
    RasterSettings,
    available_backends,
    camera_from,
    cpp_backend,
    gsplat_backend,
    rasterize,
    render,
)

CPU_BACKENDS = [b for b in available_backends() if b in ("cpp", "torch")]
PARAM_NAMES = ("means", "quats", "scales", "opacities", "colors")


def make_camera(width: int, height: int, f_scale: float = 0.9, T_cw: torch.Tensor | None = None) -> Camera:
    K = torch.tensor([[f_scale * width, 0.0, width / 2], [0.0, f_scale * width, height / 2], [0.0, 0.0, 1.0]])
    return Camera(K=K, T_cw=torch.eye(4) if T_cw is None else T_cw, width=width, height=height)


def random_scene(n: int, seed: int, depth: float = 2.0, spread: float = 0.6, scale: tuple[float, float] = (0.01, 0.09),
                 opacity: tuple[float, float] = (0.05, 0.95)) -> list[torch.Tensor]:  # fmt: skip
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([spread, 0.8 * spread, 0.3]) + torch.tensor([0, 0, depth])
    quats = torch.randn(n, 4, generator=g)
    scales = scale[0] + (scale[1] - scale[0]) * torch.rand(n, 3, generator=g)
    opac = opacity[0] + (opacity[1] - opacity[0]) * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    return [means, quats, scales, opac, colors]


def loss_weights(width: int, height: int, seed: int = 7) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(height, width, 3, generator=g, dtype=torch.float64),
            torch.randn(height, width, generator=g, dtype=torch.float64),
            torch.randn(height, width, generator=g, dtype=torch.float64))  # fmt: skip


def weighted_loss(color, depth, alpha, w) -> torch.Tensor:
    wc, wd, wa = (x.to(color.dtype) for x in w)
    return (color * wc).sum() + (depth * wd).sum() + (alpha * wa).sum()


def check_against_reference(backend: str, params: list[torch.Tensor], cam: Camera,
                            settings: RasterSettings | None = None,
                            depth_only: bool = False) -> dict[str, torch.Tensor]:  # fmt: skip
    """Forward max abs error <= 1e-5 and per-parameter gradient relative error <= 1e-4 (loss: random weights on
    colour, depth and alpha, or on depth alone). Returns the reference."""
    w = loss_weights(cam.width, cam.height)
    if depth_only:
        w = (torch.zeros_like(w[0]), w[1], torch.zeros_like(w[2]))
    ref_in = [p.clone().double().requires_grad_() for p in params]
    ref = render_reference(*ref_in, cam, settings)
    ref_grads = torch.autograd.grad(weighted_loss(ref["color"], ref["depth"], ref["alpha"], w), ref_in,
                                    allow_unused=True)  # fmt: skip
    got_in = [p.clone().requires_grad_() for p in params]
    out = render(*got_in, cam, settings, backend=backend)
    assert out.color.shape == (cam.height, cam.width, 3) and out.color.dtype == torch.float32
    assert out.depth.shape == (cam.height, cam.width) and out.alpha.shape == (cam.height, cam.width)
    for name in ("color", "depth", "alpha"):
        assert_close_reference(getattr(out, name), ref[name], 1e-5, f"{backend} {name}")
    if not out.color.requires_grad:  # nothing visible: all gradients are zero by construction
        return ref
    got_grads = torch.autograd.grad(weighted_loss(out.color, out.depth, out.alpha, w), got_in, allow_unused=True)
    for name, g, r in zip(PARAM_NAMES, got_grads, ref_grads):
        err = relative_error(g, r)
        assert err <= 1e-4, f"{backend} d{name}: relative error {err:.3e}"
    return ref


@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize("size", [(17, 13), (32, 24), (1, 1)])
def test_random_scene_matches_reference(backend: str, size: tuple[int, int]) -> None:
    W, H = size
    params = random_scene(70, seed=W * 100 + H)
    ref = check_against_reference(backend, params, make_camera(W, H), RasterSettings(background=(0.2, 0.5, 0.1)))
    assert float(ref["alpha"].detach().max()) > 0.1  # something is actually drawn


def saturated_scene(cam: Camera) -> list[torch.Tensor]:
    """Two layers of near-opaque Gaussians centred on pixel centres (clamp active) over random opaque ones."""
    g = torch.Generator().manual_seed(3)
    fx = float(cam.K[0, 0])
    layers = []
    for z, step0 in ((2.0, 0), (2.4, 1)):
        jj, ii = torch.meshgrid(torch.arange(step0, cam.width, 3), torch.arange(step0, cam.height, 3), indexing="xy")
        u, v = jj.reshape(-1) + 0.5, ii.reshape(-1) + 0.5
        layers.append(
            torch.stack([(u - cam.width / 2) * z / fx, (v - cam.height / 2) * z / fx, torch.full_like(u, z)], -1)
        )
    grid = torch.cat(layers)
    rnd = random_scene(60, seed=4, spread=0.3, scale=(0.05, 0.12), opacity=(0.9, 0.999))
    n = grid.shape[0]
    means = torch.cat([grid, rnd[0]])
    quats = torch.cat([torch.randn(n, 4, generator=g), rnd[1]])
    scales = torch.cat([0.08 + 0.04 * torch.rand(n, 3, generator=g), rnd[2]])
    opac = torch.cat([0.993 + 0.0069 * torch.rand(n, generator=g), rnd[3]])
    colors = torch.cat([torch.rand(n, 3, generator=g), rnd[4]])
    return [means, quats, scales, opac, colors]


@pytest.mark.slow
@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_saturated_pixels_and_alpha_clamp(backend: str) -> None:
    # Transmittance hits t_min (pixels stop) and the 0.99 alpha clamp is active in blended contributions.
    cam = make_camera(20, 16)
    ref = check_against_reference(backend, saturated_scene(cam), cam)
    assert int(ref["n_stopped"]) > 20, "test scene must saturate pixels (t_min termination)"
    assert int(ref["n_clamped"]) > 10, "test scene must exercise the alpha clamp"


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_centres_outside_image_still_cover_pixels(backend: str) -> None:
    W, H = 24, 18
    cam = make_camera(W, H)
    g = torch.Generator().manual_seed(5)
    n = 40
    # Centres projected 2-6 px outside every border; 2D sigma ~ 3-6 px, so they reach into the image.
    side = torch.randint(0, 4, (n,), generator=g)
    t = torch.rand(n, generator=g)
    off = 2 + 4 * torch.rand(n, generator=g)
    u = torch.where(side == 0, -off, torch.where(side == 1, W + off, t * W))
    v = torch.where(side == 2, -off, torch.where(side == 3, H + off, t * H))
    z = 1.5 + torch.rand(n, generator=g)
    fx = float(cam.K[0, 0])
    means = torch.stack([(u - W / 2) * z / fx, (v - H / 2) * z / fx, z], -1)
    params = [means, torch.randn(n, 4, generator=g), 0.1 + 0.1 * torch.rand(n, 3, generator=g),
              0.3 + 0.6 * torch.rand(n, generator=g), torch.rand(n, 3, generator=g)]  # fmt: skip
    ref = check_against_reference(backend, params, cam)
    assert float(ref["alpha"].detach().max()) > 0.05


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_non_default_settings(backend: str) -> None:
    st = RasterSettings(eps2d=0.1, extent_sigma=2.0, min_alpha=0.02, t_min=1e-3, alpha_clamp=0.9, near=1.5,
                        background=(1.0, 0.0, 0.5), tile_size=8)  # fmt: skip
    check_against_reference(backend, random_scene(60, seed=11, spread=0.4), make_camera(19, 15), st)


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_rotated_camera(backend: str) -> None:
    # Camera 0.8 m off the origin, rotated about y and x, looking at the scene centre.
    a, b = 0.35, -0.2
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    T_wc = np.eye(4)
    T_wc[:3, :3] = Ry @ Rx
    T_wc[:3, 3] = np.array([0.0, 0.0, 2.0]) - T_wc[:3, :3] @ np.array([0.0, 0.0, 2.0])
    K = np.array([[18.0, 0, 11.0], [0, 18.0, 8.0], [0, 0, 1]])
    cam = camera_from(K, T_wc, 22, 16)
    assert torch.allclose(cam.T_cw.double() @ torch.from_numpy(T_wc), torch.eye(4, dtype=torch.float64), atol=1e-6)
    check_against_reference(backend, random_scene(60, seed=13), cam)


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_empty_and_all_culled(backend: str) -> None:
    st = RasterSettings(background=(0.3, 0.2, 0.1))
    cam = make_camera(9, 7)
    empty = [torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 3)]
    out = render(*empty, cam, st, backend=backend)
    assert torch.allclose(out.color, torch.tensor(st.background).expand(7, 9, 3))
    assert float(out.depth.abs().max()) == 0.0 and float(out.alpha.abs().max()) == 0.0
    behind = random_scene(30, seed=2, depth=-2.0)
    ps = [p.clone().requires_grad_() for p in behind]
    out = render(*ps, cam, st, backend=backend)
    assert torch.allclose(out.color, torch.tensor(st.background).expand(7, 9, 3))
    assert float(out.alpha.detach().abs().max()) == 0.0
    if out.color.requires_grad:
        (out.color.sum() + out.depth.sum() + out.alpha.sum()).backward()
        for name, p in zip(PARAM_NAMES, ps):
            assert p.grad is None or float(p.grad.abs().max()) == 0.0, name


@pytest.mark.slow
@pytest.mark.skipif("cpp" not in CPU_BACKENDS, reason="C++ extension does not build here")
@pytest.mark.parametrize("depth_mode", ["center", "planar"])
def test_cpp_matches_torch_mid_size(depth_mode: str) -> None:
    params = random_scene(5000, seed=21, depth=3.0, spread=1.2, scale=(0.01, 0.05), opacity=(0.1, 0.99))
    cam = make_camera(64, 48)
    w = loss_weights(64, 48)
    outs, grads = {}, {}
    for b in ("cpp", "torch"):
        ps = [p.clone().requires_grad_() for p in params]
        out = render(*ps, cam, RasterSettings(depth_mode=depth_mode), backend=b)
        grads[b] = torch.autograd.grad(weighted_loss(out.color, out.depth, out.alpha, w), ps)
        outs[b] = out
    for name in ("color", "depth", "alpha"):
        assert_close_reference(getattr(outs["cpp"], name), getattr(outs["torch"], name), 1e-5, name)
    assert float(outs["cpp"].alpha.detach().mean()) > 0.3
    for name, gc, gt in zip(PARAM_NAMES, grads["cpp"], grads["torch"]):
        assert relative_error(gc, gt) <= 1e-4, name


def test_backend_selection_and_fallback(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    assert "torch" in available_backends()
    dev = torch.device("cpu")
    assert rasterize.resolve_backend("auto", dev) == ("cpp" if "cpp" in CPU_BACKENDS else "torch")
    assert rasterize.resolve_backend("torch", dev) == "torch"
    with pytest.raises(ValueError, match="backend"):
        rasterize.resolve_backend("opengl", dev)
    # A failing compiler: auto falls back to torch with one warning; an explicit "cpp" raises.
    monkeypatch.setattr(cpp_backend.EXTENSION, "module", None)
    monkeypatch.setattr(cpp_backend.EXTENSION, "error", "C++ rasteriser build failed: no compiler")
    monkeypatch.setattr(rasterize, "_warned_fallback", False)
    params = random_scene(10, seed=1)
    with caplog.at_level(logging.WARNING, logger="opengs_fusion.render.rasterize"):
        out = render(*params, make_camera(8, 6))
        render(*params, make_camera(8, 6))
    assert sum("falling back" in r.message for r in caplog.records) == 1
    ref = render_reference(*params, make_camera(8, 6))
    assert_close_reference(out.color, ref["color"], 1e-5, "fallback color")
    with pytest.raises(RuntimeError, match="build failed"):
        render(*params, make_camera(8, 6), backend="cpp")


@pytest.mark.skipif(gsplat_backend.is_available(), reason="gsplat usable here: covered by the device check")
def test_gsplat_unavailable_is_clean() -> None:
    assert "gsplat" not in available_backends()
    with pytest.raises(RuntimeError, match="gsplat"):
        render(*random_scene(5, seed=0), make_camera(8, 6), backend="gsplat")


def test_bad_inputs_name_the_argument() -> None:
    good = random_scene(4, seed=0)
    cam = make_camera(8, 6)
    for i, name in enumerate(PARAM_NAMES):
        bad = list(good)
        bad[i] = torch.zeros(4, 7) if i != 3 else torch.zeros(4, 2)
        with pytest.raises(ValueError, match=name):
            render(*bad, cam)
    bad = list(good)
    bad[4] = torch.zeros(5, 3)
    with pytest.raises(ValueError, match="colors"):
        render(*bad, cam)
    with pytest.raises(ValueError, match="camera.K"):
        render(*good, Camera(K=torch.eye(4), T_cw=torch.eye(4), width=8, height=6))
    with pytest.raises(ValueError, match="camera.width"):
        render(*good, make_camera(0, 6))
    with pytest.raises(ValueError, match="T_wc"):
        camera_from(np.eye(3), np.eye(3), 8, 6)


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_jacobian_clamp_near_the_camera_plane(backend: str) -> None:
    """Gaussians just in front of the camera but far to the side (x/z beyond the widened frustum) are rendered with
    the clamped Jacobian, so they do not smear over the whole image; forward and gradients still match."""
    cam = make_camera(24, 18)
    g = torch.Generator().manual_seed(3)
    n = 12
    # x/z and y/z in [2, 6] (the widened frustum limit is ~0.9): all clamped, on both sides
    z = 0.05 + 0.1 * torch.rand(n, generator=g)
    side = torch.where(torch.rand(n, generator=g) > 0.5, 1.0, -1.0)
    xz = side * (2 + 4 * torch.rand(n, generator=g))
    means_off = torch.stack([xz * z, (torch.rand(n, generator=g) - 0.5) * 8 * z, z], -1)
    far = random_scene(30, seed=4)
    params = [torch.cat([means_off, far[0]]), torch.cat([torch.randn(n, 4, generator=g), far[1]]),
              torch.cat([torch.full((n, 3), 0.03), far[2]]), torch.cat([torch.full((n,), 0.9), far[3]]),
              torch.cat([torch.rand(n, 3, generator=g), far[4]])]  # fmt: skip
    check_against_reference(backend, params, cam)
    # without the clamp these would cover the image: with it the image is dominated by the far scene
    only_off = render(*[p[:n] for p in params], cam, backend=backend)
    assert float(only_off.alpha.mean()) < 0.5


PLANAR = RasterSettings(depth_mode="planar")


def test_depth_mode_is_validated() -> None:
    assert RasterSettings().depth_mode == "center"
    with pytest.raises(ValueError, match="depth_mode"):
        RasterSettings(depth_mode="median")


@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize(
    "case", ["random", "rotated", pytest.param("saturated", marks=pytest.mark.slow), "clamped_jacobian", "settings"]
)
def test_planar_depth_matches_reference(backend: str, case: str) -> None:
    """Planar per-pixel depth z + s . (p - mu2d): forward and every gradient against the float64 reference, on scenes
    that exercise a rotated camera (W != I), t_min stops + the alpha clamp, the clamped Jacobian and non-default
    settings; the depth images must differ from centre depth (the slope term is really exercised)."""
    st = dataclasses.replace(PLANAR, background=(0.2, 0.5, 0.1))
    if case == "random":
        cam, params = make_camera(17, 13), random_scene(70, seed=31)
    elif case == "rotated":
        a, b = 0.35, -0.2
        Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        Rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
        T_wc = np.eye(4)
        T_wc[:3, :3] = Ry @ Rx
        T_wc[:3, 3] = np.array([0.3, -0.1, 0.2])
        cam = camera_from(np.array([[18.0, 0, 11.0], [0, 18.0, 8.0], [0, 0, 1]]), T_wc, 22, 16)
        params = random_scene(60, seed=13, scale=(0.02, 0.12))
    elif case == "saturated":
        cam = make_camera(20, 16)
        params = saturated_scene(cam)
    elif case == "clamped_jacobian":
        cam = make_camera(24, 18)
        g = torch.Generator().manual_seed(8)
        n = 10
        z = 0.05 + 0.1 * torch.rand(n, generator=g)
        xz = torch.where(torch.rand(n, generator=g) > 0.5, 1.0, -1.0) * (1.5 + 2 * torch.rand(n, generator=g))
        far = random_scene(30, seed=9)
        yz = (torch.rand(n, generator=g) - 0.5) * 4
        near = [torch.stack([xz * z, yz * z, z], -1), torch.randn(n, 4, generator=g), torch.full((n, 3), 0.03),
                torch.full((n,), 0.9), torch.rand(n, 3, generator=g)]  # fmt: skip
        params = [torch.cat([a, b]) for a, b in zip(near, far)]
    else:
        st = RasterSettings(eps2d=0.1, extent_sigma=2.0, min_alpha=0.02, t_min=1e-3, alpha_clamp=0.9, near=1.5,
                            background=(1.0, 0.0, 0.5), tile_size=8, depth_mode="planar")  # fmt: skip
        cam, params = make_camera(19, 15), random_scene(60, seed=11, spread=0.4)
    ref = check_against_reference(backend, params, cam, st)
    check_against_reference(backend, params, cam, st, depth_only=True)  # gradients of the depth term alone
    centre = render_reference(*params, cam, dataclasses.replace(st, depth_mode="center"))
    assert float(ref["alpha"].detach().max()) > 0.1
    assert torch.equal(ref["alpha"].detach(), centre["alpha"]) and torch.equal(ref["color"].detach(), centre["color"])
    assert float((ref["depth"].detach() - centre["depth"]).abs().max()) > 1e-3, "slope term must change the depth"


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_depth_mode_changes_only_the_depth(backend: str) -> None:
    """Colour and alpha (and their gradients) are bit-for-bit the same in both modes; an explicit "center" is the
    default, bit for bit."""
    params = random_scene(200, seed=17, scale=(0.02, 0.1))
    cam = make_camera(40, 30)
    res = {}
    for name, st in (("default", RasterSettings()), ("center", RasterSettings(depth_mode="center")),
                     ("planar", PLANAR)):  # fmt: skip
        ps = [p.clone().requires_grad_() for p in params]
        out = render(*ps, cam, st, backend=backend)
        grads = torch.autograd.grad(out.color.sum() + out.alpha.sum(), ps)
        res[name] = (out, grads)
    for name in ("center", "planar"):
        out, grads = res[name]
        assert torch.equal(out.color, res["default"][0].color) and torch.equal(out.alpha, res["default"][0].alpha)
        assert all(torch.equal(g, g0) for g, g0 in zip(grads, res["default"][1]))
    assert torch.equal(res["center"][0].depth, res["default"][0].depth)
    assert not torch.equal(res["planar"][0].depth, res["default"][0].depth)


def tilted_plane_scene() -> tuple[list[torch.Tensor], Camera, float, float]:
    """Flat Gaussians (in-plane std 3.9 cm ~ 2.3 px, normal std 1 mm, 3 cm jittered grid, opacity 0.8) on the plane
    z = z0 + slope * y in the camera frame (a floor seen at 50 degrees incidence), covering the whole view of a
    48 x 36 camera with f = 120 px. Returns params, camera, z0, slope."""
    z0, slope, spacing = 2.0, 1.2, 0.03
    cam = make_camera(48, 36, f_scale=2.5)
    f = float(cam.K[0, 0])
    rx, ry = 24 / f, 18 / f
    zmax = z0 / (1 - slope * ry)
    ys = torch.arange(-ry * z0 / (1 + slope * ry) - 3 * spacing, ry * zmax + 3 * spacing, spacing)
    xs = torch.arange(-rx * zmax - 3 * spacing, rx * zmax + 3 * spacing, spacing)
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    g = torch.Generator().manual_seed(2)
    xx = xx + 0.2 * spacing * torch.randn(xx.shape, generator=g)
    yy = yy + 0.2 * spacing * torch.randn(yy.shape, generator=g)
    means = torch.stack([xx.reshape(-1), yy.reshape(-1), z0 + slope * yy.reshape(-1)], -1)
    n = means.shape[0]
    th = math.atan(slope)  # rotation about x that takes e_z to the plane normal (0, -sin th, cos th)
    quats = torch.tensor([math.cos(th / 2), math.sin(th / 2), 0.0, 0.0]).expand(n, 4).clone()
    scales = torch.tensor([1.3 * spacing, 1.3 * spacing, 1e-3]).expand(n, 3).clone()
    return [means, quats, scales, torch.full((n,), 0.8), torch.rand(n, 3, generator=g)], cam, z0, slope


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_planar_depth_on_a_tilted_plane(backend: str) -> None:
    """Alpha-normalised depth of a slanted surface: planar depth follows the true plane per pixel (what remains is
    the linearisation: perspective curvature and the eps2d dilation); centre depth is biased towards the nearer
    Gaussians (front-to-back blending)."""
    params, cam, z0, slope = tilted_plane_scene()
    fy, cy = float(cam.K[1, 1]), float(cam.K[1, 2])
    ry = (torch.arange(cam.height, dtype=torch.float64) + 0.5 - cy) / fy
    true = (z0 / (1 - slope * ry))[:, None].expand(cam.height, cam.width)  # ray z where it meets the plane
    mean_err, max_err = {}, {}
    for mode in ("center", "planar"):
        with torch.no_grad():
            out = render(*params, cam, RasterSettings(depth_mode=mode), backend=backend)
        assert float(out.alpha.min()) > 0.99, "the plane must cover every pixel"
        err = (out.depth.double() / out.alpha.double() - true).abs()
        mean_err[mode], max_err[mode] = float(err.mean()), float(err.max())
    assert mean_err["center"] > 0.03, mean_err  # the bias this mode exists to remove (~4 cm)
    assert mean_err["planar"] < 0.01 and max_err["planar"] < 0.02, (mean_err, max_err)
    assert mean_err["planar"] < 0.25 * mean_err["center"], mean_err


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_planar_depth_as_feature_channels(backend: str) -> None:
    """The gsplat backend's planar decomposition (per-Gaussian channels a, s_x, s_y blended like colours, then
    A + Gx (px - W/2) + Gy (py - H/2)) reproduces planar depth and its gradients; here the blending is done by a CPU
    backend's colour path (background 0) instead of gsplat's."""
    params = random_scene(80, seed=23, scale=(0.02, 0.12))
    cam = make_camera(21, 15)
    wd = loss_weights(cam.width, cam.height)[1].float()
    ps = [p.clone().requires_grad_() for p in params]
    direct = render(*ps, cam, PLANAR, backend=backend)
    g_direct = torch.autograd.grad((direct.depth * wd).sum(), ps[:4])
    qs = [p.clone().requires_grad_() for p in params]
    feats = gsplat_backend.planar_depth_features(GaussianInputs(*qs), cam, PLANAR)
    chan = render(*qs[:4], feats, cam, PLANAR, backend=backend)
    depth = gsplat_backend.planar_depth_from_channels(chan.color, cam)
    assert_close_reference(depth, direct.depth, 1e-5, "planar depth from channels")
    assert float(direct.alpha.detach().max()) > 0.5
    g_chan = torch.autograd.grad((depth * wd).sum(), qs[:4])
    for name, a, b in zip(PARAM_NAMES, g_chan, g_direct):
        assert relative_error(a, b) <= 1e-4, name
