"""The Gaussian map: parameters, links to voxels and keyframes, and the Adam state that follows the rows.

Parameters are stored raw (the optimiser works on them) and activated for rendering:

==================  ==============  ===========================================================
field               raw dtype/shape  activation
==================  ==============  ===========================================================
``means``           float32 [N, 3]  identity (world frame, metres)
``quats``           float32 [N, 4]  normalise; order (w, x, y, z), rotation local -> world
``log_scales``      float32 [N, 3]  exp -> standard deviations in metres
``opacity_logits``  float32 [N]     sigmoid -> opacity in (0, 1)
``colors``          float32 [N, 3]  clamp to [0, 1] (RGB; no spherical harmonics, as the viewer)
==================  ==============  ===========================================================

Bookkeeping per row: ``ids`` int64 (stable, never reused), ``voxel_ids`` int64 (the voxel of the Gaussian's centre
at creation, see :mod:`opengs_fusion.map.voxels`), ``keyframes`` int32 (index of the creating keyframe).

The Adam moments live here too (rather than in a ``torch.optim`` object) so that adding, removing and editing rows
keeps optimiser state aligned, and so that checkpoints capture it: a resumed run continues exactly.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from opengs_fusion.map.snapshot import GaussianArrays

PARAMS = ("means", "quats", "log_scales", "opacity_logits", "colors")
_SHAPES = {"means": (3,), "quats": (4,), "log_scales": (3,), "opacity_logits": (), "colors": (3,)}


@dataclasses.dataclass
class AdamConfig:
    """Adam settings with GS-ICP SLAM's learning rates (docs/design.md).

    Attributes:
        lr_means: 1.6e-6 x 2.5 = 4e-6 (GS-ICP position rate scaled by its scene extent factor).
        lr_colors: 2.5e-3 (GS-ICP feature rate).
        lr_opacity: 0.05.
        lr_scales: 5e-3.
        lr_quats: 1e-3.
        beta1, beta2: 0.9, 0.999.
        eps: 1e-15 (GS-ICP).
    """

    lr_means: float = 4e-6
    lr_colors: float = 2.5e-3
    lr_opacity: float = 0.05
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-15

    def lr(self, name: str) -> float:
        return {
            "means": self.lr_means,
            "quats": self.lr_quats,
            "log_scales": self.lr_scales,
            "opacity_logits": self.lr_opacity,
            "colors": self.lr_colors,
        }[name]


@dataclasses.dataclass
class GaussianRows:
    """Raw rows of some Gaussians, captured so that an undo can write them back exactly.

    Attributes:
        ids: int64 [n] stable ids. params / exp_avg / exp_avg_sq: name -> float32 [n, ...] raw values and Adam
        moments (see the module docstring). voxel_ids: int64 [n]. keyframes: int32 [n].
    """

    ids: np.ndarray
    params: dict[str, np.ndarray]
    exp_avg: dict[str, np.ndarray]
    exp_avg_sq: dict[str, np.ndarray]
    voxel_ids: np.ndarray
    keyframes: np.ndarray


def inverse_sigmoid(x: torch.Tensor | np.ndarray) -> torch.Tensor:
    x = torch.as_tensor(x, dtype=torch.float32).clamp(1e-6, 1 - 1e-6)
    return torch.log(x / (1 - x))


class GaussianMap:
    """A growable set of Gaussians (CPU or CUDA torch tensors)."""

    def __init__(self, device: str | torch.device = "cpu") -> None:
        self.device = torch.device(device)
        self.params: dict[str, torch.Tensor] = {
            k: torch.zeros((0, *_SHAPES[k]), dtype=torch.float32, device=self.device) for k in PARAMS
        }
        self.exp_avg = {k: torch.zeros_like(v) for k, v in self.params.items()}
        self.exp_avg_sq = {k: torch.zeros_like(v) for k, v in self.params.items()}
        self.adam_steps = 0
        self.ids = torch.zeros(0, dtype=torch.int64, device=self.device)
        self.voxel_ids = torch.zeros(0, dtype=torch.int64, device=self.device)
        self.keyframes = torch.zeros(0, dtype=torch.int32, device=self.device)
        self.next_id = 0

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes of the tensors held: parameters with their gradients, both Adam moments, ids, voxel and keyframe
        links (storage sizes, so a view counts its whole storage once per tensor)."""
        ts = [*self.params.values(), *self.exp_avg.values(), *self.exp_avg_sq.values(), self.ids, self.voxel_ids,
              self.keyframes]
        ts += [t.grad for t in self.params.values() if t.grad is not None]
        return int(sum(t.untyped_storage().nbytes() for t in ts))

    # ------------------------------------------------------------------------------------------------------------
    # Activated views
    @property
    def means(self) -> torch.Tensor:
        return self.params["means"]

    def activated(self) -> dict[str, torch.Tensor]:
        """Differentiable activated parameters (for rendering): means, quats (unit), scales, opacities, colors."""
        p = self.params
        q = p["quats"]
        return {
            "means": p["means"],
            "quats": q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12),
            "scales": torch.exp(p["log_scales"]),
            "opacities": torch.sigmoid(p["opacity_logits"]),
            "colors": p["colors"].clamp(0.0, 1.0),
        }

    # ------------------------------------------------------------------------------------------------------------
    # Add / remove / select
    def add(
        self,
        means: np.ndarray | torch.Tensor,
        quats: np.ndarray | torch.Tensor,
        scales: np.ndarray | torch.Tensor,
        opacities: np.ndarray | torch.Tensor,
        colors: np.ndarray | torch.Tensor,
        voxel_ids: np.ndarray | torch.Tensor,
        keyframe: int | np.ndarray,
        ids: np.ndarray | None = None,
    ) -> torch.Tensor:
        """Append Gaussians given in activated form (scales in metres, opacities in (0,1)).

        Args:
            means: [M, 3] world metres. quats: [M, 4] (w, x, y, z). scales: [M, 3] metres (> 0).
            opacities: [M] in (0, 1). colors: [M, 3] RGB in [0, 1]. voxel_ids: int64 [M].
            keyframe: creating keyframe index (scalar or int32 [M]).
            ids: optional stable ids to reuse (undo of a delete, checkpoint load); fresh ids otherwise.
        Returns:
            int64 [M] ids of the new Gaussians.
        """
        dev = self.device

        def t(x: np.ndarray | torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x, dtype=dtype).to(dev)

        m = t(means).reshape(-1, 3)
        M = m.shape[0]
        new = {
            "means": m,
            "quats": t(quats).reshape(M, 4),
            "log_scales": torch.log(t(scales).reshape(M, 3).clamp_min(1e-8)),
            "opacity_logits": inverse_sigmoid(t(opacities).reshape(M)).to(dev),
            "colors": t(colors).reshape(M, 3),
        }
        if ids is None:
            new_ids = torch.arange(self.next_id, self.next_id + M, dtype=torch.int64, device=dev)
        else:
            new_ids = t(ids, torch.int64).reshape(M)
        self.next_id = max(self.next_id, int(new_ids.max().item()) + 1 if M else self.next_id)
        kf = torch.as_tensor(keyframe, dtype=torch.int32).to(dev).expand(M) if np.ndim(keyframe) == 0 else t(
            keyframe, torch.int32
        )
        with torch.no_grad():
            for k in PARAMS:
                self.params[k] = torch.cat([self.params[k].detach(), new[k]], 0).contiguous()
                self.exp_avg[k] = torch.cat([self.exp_avg[k], torch.zeros_like(new[k])], 0)
                self.exp_avg_sq[k] = torch.cat([self.exp_avg_sq[k], torch.zeros_like(new[k])], 0)
        self.ids = torch.cat([self.ids, new_ids])
        self.voxel_ids = torch.cat([self.voxel_ids, t(voxel_ids, torch.int64).reshape(M)])
        self.keyframes = torch.cat([self.keyframes, kf.reshape(M)])
        return new_ids

    def keep(self, mask: torch.Tensor | np.ndarray) -> int:
        """Keep only rows where ``mask`` (bool [N]) is True; returns the number removed."""
        mask = torch.as_tensor(mask, dtype=torch.bool, device=self.device)
        removed = int((~mask).sum().item())
        if removed == 0:
            return 0
        with torch.no_grad():
            for k in PARAMS:
                self.params[k] = self.params[k].detach()[mask].contiguous()
                self.exp_avg[k] = self.exp_avg[k][mask]
                self.exp_avg_sq[k] = self.exp_avg_sq[k][mask]
        self.ids = self.ids[mask]
        self.voxel_ids = self.voxel_ids[mask]
        self.keyframes = self.keyframes[mask]
        return removed

    def rows_of(self, ids: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Row indices (int64) of the given stable ids that are present (missing ids are dropped)."""
        q = torch.as_tensor(np.asarray(ids), dtype=torch.int64, device=self.device)
        if len(self) == 0 or q.numel() == 0:
            return torch.zeros(0, dtype=torch.int64, device=self.device)
        # ids are appended in increasing order but undo/load may reinsert: sort to search.
        order = torch.argsort(self.ids)
        sorted_ids = self.ids[order]
        pos = torch.searchsorted(sorted_ids, q).clamp_max(len(self) - 1)
        hit = sorted_ids[pos] == q
        return order[pos[hit]]

    def to_arrays(self, rows: torch.Tensor | None = None) -> GaussianArrays:
        """Activated copy as numpy (optionally of some rows)."""
        with torch.no_grad():
            a = self.activated()
            sel = (lambda x: x[rows]) if rows is not None else (lambda x: x)
            return GaussianArrays(
                ids=sel(self.ids).cpu().numpy().copy(),
                means=sel(a["means"]).cpu().numpy().astype(np.float32, copy=True),
                quats=sel(a["quats"]).cpu().numpy().astype(np.float32, copy=True),
                scales=sel(a["scales"]).cpu().numpy().astype(np.float32, copy=True),
                opacities=sel(a["opacities"]).cpu().numpy().astype(np.float32, copy=True),
                colors=sel(a["colors"]).cpu().numpy().astype(np.float32, copy=True),
                voxel_ids=sel(self.voxel_ids).cpu().numpy().copy(),
                keyframes=sel(self.keyframes).cpu().numpy().astype(np.int32, copy=True),
            )

    # ------------------------------------------------------------------------------------------------------------
    # Exact capture / restore (undo) and state export / import (checkpoints)
    def capture_rows(self, ids: np.ndarray | torch.Tensor) -> GaussianRows:
        """Copy the raw rows (parameters, moments, links) of the present Gaussians among ``ids``."""
        rows = self.rows_of(ids)

        def c(x: torch.Tensor) -> np.ndarray:
            return x[rows].detach().cpu().numpy().copy()

        return GaussianRows(
            ids=c(self.ids), params={k: c(self.params[k]) for k in PARAMS},
            exp_avg={k: c(self.exp_avg[k]) for k in PARAMS}, exp_avg_sq={k: c(self.exp_avg_sq[k]) for k in PARAMS},
            voxel_ids=c(self.voxel_ids), keyframes=c(self.keyframes),
        )

    def restore_rows(self, saved: GaussianRows) -> None:
        """Write captured rows back bit-for-bit; Gaussians missing from the map (deleted) are re-added with their
        ids first."""
        if len(saved.ids) == 0:
            return
        present = np.isin(saved.ids, self.ids.cpu().numpy())
        if not present.all():
            m = ~present
            p = saved.params
            self.add(
                means=p["means"][m], quats=p["quats"][m], scales=np.exp(p["log_scales"][m]),
                opacities=1.0 / (1.0 + np.exp(-p["opacity_logits"][m].astype(np.float64))), colors=p["colors"][m],
                voxel_ids=saved.voxel_ids[m], keyframe=saved.keyframes[m], ids=saved.ids[m],
            )
        rows = self.rows_of(saved.ids)
        dev = self.device
        with torch.no_grad():
            for k in PARAMS:
                self.params[k] = self.params[k].detach()
                self.params[k][rows] = torch.from_numpy(saved.params[k]).to(dev)
                self.exp_avg[k][rows] = torch.from_numpy(saved.exp_avg[k]).to(dev)
                self.exp_avg_sq[k][rows] = torch.from_numpy(saved.exp_avg_sq[k]).to(dev)
        self.voxel_ids[rows] = torch.from_numpy(saved.voxel_ids).to(dev)
        self.keyframes[rows] = torch.from_numpy(saved.keyframes).to(dev)

    def export_state(self) -> dict:
        """Numpy copies of everything (raw parameters, Adam moments and step count, ids, links, ``next_id``)."""

        def t(x: torch.Tensor) -> np.ndarray:
            return x.detach().cpu().numpy().copy()

        return {
            "device": str(self.device),
            "params": {k: t(self.params[k]) for k in PARAMS},
            "exp_avg": {k: t(self.exp_avg[k]) for k in PARAMS},
            "exp_avg_sq": {k: t(self.exp_avg_sq[k]) for k in PARAMS},
            "adam_steps": int(self.adam_steps),
            "ids": t(self.ids),
            "voxel_ids": t(self.voxel_ids),
            "keyframes": t(self.keyframes),
            "next_id": int(self.next_id),
        }

    def import_state(self, state: dict) -> None:
        """Replace everything with an :meth:`export_state` dict (copied onto this map's device; ``state["device"]``
        is ignored).

        Raises:
            ValueError: the arrays disagree on the number of rows.
        """
        dev = self.device

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.array(a, copy=True)).to(dev)

        self.params = {k: t(state["params"][k]).contiguous() for k in PARAMS}
        self.exp_avg = {k: t(state["exp_avg"][k]) for k in PARAMS}
        self.exp_avg_sq = {k: t(state["exp_avg_sq"][k]) for k in PARAMS}
        self.adam_steps = int(state["adam_steps"])
        self.ids = t(state["ids"])
        self.voxel_ids = t(state["voxel_ids"])
        self.keyframes = t(state["keyframes"])
        self.next_id = int(state["next_id"])
        n = len(self)
        for k in PARAMS:
            for d in (self.params, self.exp_avg, self.exp_avg_sq):
                if d[k].shape[0] != n:
                    raise ValueError(f"Gaussian array {k} has {d[k].shape[0]} rows, expected {n}")

    # ------------------------------------------------------------------------------------------------------------
    # Optimisation
    def leaf_params(self) -> dict[str, torch.Tensor]:
        """Make the raw parameters autograd leaves and return them (call before a forward pass)."""
        for k in PARAMS:
            self.params[k] = self.params[k].detach().requires_grad_(True)
        return self.params

    @torch.no_grad()
    def adam_step(self, config: AdamConfig) -> None:
        """One Adam step on every parameter that has a gradient; clears the gradients."""
        self.adam_steps += 1
        b1, b2 = config.beta1, config.beta2
        bc1 = 1 - b1**self.adam_steps
        bc2 = 1 - b2**self.adam_steps
        fused = getattr(torch, "_fused_adam_", None)
        for k in PARAMS:
            p = self.params[k]
            g = p.grad
            if g is None:
                continue
            m = self.exp_avg[k]
            v = self.exp_avg_sq[k]
            if fused is not None and p.is_contiguous() and g.is_contiguous():
                # one fused kernel per tensor (same update as below: lr / bc1 * m / (sqrt(v / bc2) + eps))
                step = torch.tensor(float(self.adam_steps), dtype=torch.float32, device=p.device)
                fused([p.data], [g], [m], [v], [], [step], lr=config.lr(k), beta1=b1, beta2=b2, weight_decay=0.0,
                      eps=config.eps, amsgrad=False, maximize=False)
            else:
                m.mul_(b1).add_(g, alpha=1 - b1)
                v.mul_(b2).addcmul_(g, g, value=1 - b2)
                denom = (v / bc2).sqrt_().add_(config.eps)
                p.data.addcdiv_(m, denom, value=-config.lr(k) / bc1)
            p.grad = None
        self.params["colors"].clamp_(0.0, 1.0)

    # ------------------------------------------------------------------------------------------------------------
    # Rigid / scale edits (used by the edit module through HybridMap)
    @torch.no_grad()
    def transform_rows(self, rows: torch.Tensor, A: np.ndarray, t: np.ndarray, pivot: np.ndarray | None = None) -> None:
        """Apply the affine map x' = A (x - pivot) + pivot + t to the rows' Gaussians, exactly.

        Means move with the map; each covariance becomes A Sigma A^T, re-factorised as R' diag(s'^2) R'^T by an SVD
        of A R diag(s) (so non-uniform scaling of rotated Gaussians is exact, not approximated).

        Args:
            rows: int64 row indices.
            A: [3, 3] linear part (rotation times scale), world frame.
            t: [3] translation, metres.
            pivot: [3] point the linear part acts about (e.g. the object's box centre); origin if None.
        """
        dev = self.device
        At = torch.as_tensor(A, dtype=torch.float64, device=dev)
        tt = torch.as_tensor(t, dtype=torch.float64, device=dev)
        pv = torch.as_tensor(pivot if pivot is not None else np.zeros(3), dtype=torch.float64, device=dev)
        x = self.params["means"][rows].to(torch.float64) - pv
        self.params["means"][rows] = (x @ At.T + pv + tt).to(torch.float32)
        q = self.params["quats"][rows]
        Rg = quat_to_rotmat(q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)).to(torch.float64)
        AtA = At.T @ At
        c2 = AtA.diagonal().mean()
        if torch.allclose(AtA, c2 * torch.eye(3, dtype=torch.float64, device=dev), atol=1e-9) and torch.det(At) > 0:
            # similarity transform: rotate the frames, scale uniformly; axis order is kept
            c = torch.sqrt(c2)
            self.params["quats"][rows] = rotmat_to_quat((At / c)[None] @ Rg)
            self.params["log_scales"][rows] = self.params["log_scales"][rows] + torch.log(c).to(torch.float32)
            return
        sc = torch.exp(self.params["log_scales"][rows].to(torch.float64))
        M = At[None] @ Rg * sc[:, None, :]  # [M, 3, 3] = A R diag(s)
        U, S, _ = torch.linalg.svd(M)
        det = torch.linalg.det(U)
        U[:, :, 2] *= torch.where(det < 0, -1.0, 1.0)[:, None]
        self.params["quats"][rows] = rotmat_to_quat(U)
        self.params["log_scales"][rows] = torch.log(S.clamp_min(1e-8)).to(torch.float32)


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions [M, 4] (w, x, y, z) -> rotation matrices [M, 3, 3]."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [M, 3, 3] -> unit quaternions [M, 4] (w, x, y, z), w >= 0 (Shepperd's method)."""
    R = R.to(torch.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = torch.stack([tr, m00, m11, m22], -1)
    k = cand.argmax(-1)
    q = torch.zeros((*R.shape[:-2], 4), dtype=torch.float64, device=R.device)
    # case w largest
    s = torch.sqrt((1 + tr).clamp_min(1e-12)) * 2
    qw = torch.stack([0.25 * s, (R[..., 2, 1] - R[..., 1, 2]) / s, (R[..., 0, 2] - R[..., 2, 0]) / s,
                      (R[..., 1, 0] - R[..., 0, 1]) / s], -1)
    s = torch.sqrt((1 + m00 - m11 - m22).clamp_min(1e-12)) * 2
    qx = torch.stack([(R[..., 2, 1] - R[..., 1, 2]) / s, 0.25 * s, (R[..., 0, 1] + R[..., 1, 0]) / s,
                      (R[..., 0, 2] + R[..., 2, 0]) / s], -1)
    s = torch.sqrt((1 + m11 - m00 - m22).clamp_min(1e-12)) * 2
    qy = torch.stack([(R[..., 0, 2] - R[..., 2, 0]) / s, (R[..., 0, 1] + R[..., 1, 0]) / s, 0.25 * s,
                      (R[..., 1, 2] + R[..., 2, 1]) / s], -1)
    s = torch.sqrt((1 + m22 - m00 - m11).clamp_min(1e-12)) * 2
    qz = torch.stack([(R[..., 1, 0] - R[..., 0, 1]) / s, (R[..., 0, 2] + R[..., 2, 0]) / s,
                      (R[..., 1, 2] + R[..., 2, 1]) / s, 0.25 * s], -1)
    for i, qi in enumerate((qw, qx, qy, qz)):
        q = torch.where((k == i)[..., None], qi, q)
    q = q * torch.where(q[..., :1] < 0, -1.0, 1.0)
    return (q / q.norm(dim=-1, keepdim=True)).to(torch.float32)
