"""Keyframe poses optimised with the Gaussians (MonoGS-style joint mapping), for tracked keyframes.

A tracked pose carries the tracker's error (a few millimetres per frame, centimetres of drift), and Gaussians
trained from keyframes whose poses disagree blur. Each mapping iteration on a refined keyframe also steps a small
camera update of that keyframe with its own Adam, from the same render's gradients with respect to the Gaussians
(``render.pose_delta.camera_update_grad``: no second render); the update is then folded into the keyframe's pose and
reset to zero (the Adam moments carry on, as MonoGS does). The first keyframe is never
moved: it fixes the world frame.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from opengs_fusion.render.pose_delta import apply_delta, camera_update_grad


@dataclasses.dataclass
class KeyframePoseConfig:
    """Settings of the keyframe-pose refinement.

    Attributes:
        enabled: refine the poses of tracked keyframes (assumption: on; dataset poses are never changed).
        lr_rotation: Adam step of the rotation update, radians (assumption: 3e-3, about 0.17 degrees; measured
            against 1e-3 to 1e-2 on both tracking benchmark sequences, docs/decisions.md "Keyframe poses").
        lr_translation: Adam step of the translation update, metres (assumption: 3e-3; 1e-3 gave the same PSNR but
            2.7 instead of 2.3 cm ATE on 7-Scenes).
    """

    enabled: bool = True
    lr_rotation: float = 3e-3
    lr_translation: float = 3e-3


class KeyframePoses:
    """The per-keyframe camera updates and their optimisers (state of the mapper, not of the map)."""

    def __init__(self, config: KeyframePoseConfig) -> None:
        self.config = config
        self._updates: dict[int, tuple[torch.Tensor, torch.Tensor, torch.optim.Adam]] = {}

    def add(self, k: int) -> None:
        """Refine keyframe ``k`` from now on (the first keyframe, 0, is never refined)."""
        if self.config.enabled and k > 0 and k not in self._updates:
            phi = torch.zeros(3, requires_grad=True)
            rho = torch.zeros(3, requires_grad=True)
            opt = torch.optim.Adam([{"params": [phi], "lr": self.config.lr_rotation},
                                    {"params": [rho], "lr": self.config.lr_translation}])
            self._updates[k] = (phi, rho, opt)

    def refines(self, k: int) -> bool:
        return k in self._updates

    def refined(self) -> list[int]:
        """The refined keyframes' indices, ascending."""
        return sorted(self._updates)

    def step(self, k: int, T_wc: np.ndarray, means: torch.Tensor, quats: torch.Tensor, grad_means: torch.Tensor,
             grad_quats: torch.Tensor) -> np.ndarray:
        """One Adam step on keyframe k's update from the gradients of a render at its pose (after ``backward``:
        means [N, 3] and quats [N, 4] as rendered, world frame, with their gradients); returns the new
        camera-to-world pose float64 [4, 4] with the update folded in (the update is back at zero)."""
        phi, rho, opt = self._updates[k]
        T_cw = np.linalg.inv(np.asarray(T_wc, np.float64))
        phi.grad, rho.grad = camera_update_grad(T_cw, means, quats, grad_means, grad_quats)
        opt.step()
        T_new = np.linalg.inv(apply_delta(T_cw, phi, rho))
        T_new[3] = (0.0, 0.0, 0.0, 1.0)
        opt.zero_grad(set_to_none=True)
        with torch.no_grad():
            phi.zero_()
            rho.zero_()
        return T_new
