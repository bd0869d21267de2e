"""A differentiable camera update for the rasteriser: Gaussians moved into a camera frame through a small pose change.

The backends take the camera as a constant, so a pose is optimised by moving the Gaussians instead: with the
estimate's world-to-camera transform T_cw0 and an update D = (exp(phi), rho) applied on the camera side
(T_cw = D T_cw0), the means become ``R_D (R0 x + t0) + rho`` and the rotations ``q_D q0 q``; rendering them with
the identity camera is the render at T_cw, and autograd carries the rasteriser's gradients with respect to means and
rotations to (phi, rho). Used by the tracker's photometric step and by the mapper's keyframe-pose refinement.
"""

from __future__ import annotations

import numpy as np
import torch


def quat_of_rotvec(phi: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) [4] of a rotation vector [3] (radians), differentiable at 0."""
    theta2 = (phi * phi).sum()
    theta = torch.sqrt(theta2 + 1e-24)
    half = 0.5 * theta
    k = torch.where(theta2 > 1e-12, torch.sin(half) / theta, 0.5 - theta2 / 48.0)
    return torch.cat([torch.cos(half).reshape(1), k * phi])


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of quaternions (w, x, y, z): a [4] or [N, 4], b [N, 4] -> [N, 4]."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def rotmat_of_quat(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrix [3, 3] of a unit quaternion (w, x, y, z) [4]."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])])


def quat_of_rotmat(R: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) float64 [4] of a rotation matrix [3, 3]."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def to_camera(means: torch.Tensor, quats: torch.Tensor, T_cw: np.ndarray,
              phi: torch.Tensor | None = None, rho: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussians in the camera frame of ``D T_cw`` (differentiable in means, quats, phi and rho).

    Args:
        means: float32 [N, 3] world metres. quats: [N, 4] (w, x, y, z), world frame (normalised here).
        T_cw: float64 [4, 4] world-to-camera estimate.
        phi: float32 [3] rotation vector of the update (radians, camera side), None = 0.
        rho: float32 [3] translation of the update (metres, camera frame), None = 0.
    Returns:
        (means float32 [N, 3] camera metres, quats [N, 4] camera frame, unit).
    """
    R0 = torch.from_numpy(np.ascontiguousarray(T_cw[:3, :3], np.float32)).to(means.device)
    t0 = torch.from_numpy(np.ascontiguousarray(T_cw[:3, 3], np.float32)).to(means.device)
    q0 = torch.from_numpy(quat_of_rotmat(T_cw[:3, :3]).astype(np.float32)).to(means.device)
    if phi is not None:
        qd = quat_of_rotvec(phi)
        Rd = rotmat_of_quat(qd)
        R0, t0, q0 = Rd @ R0, Rd @ t0, quat_mul(qd, q0[None])[0]
    if rho is not None:
        t0 = t0 + rho
    q = quats / quats.norm(dim=-1, keepdim=True)
    return means @ R0.T + t0, quat_mul(q0, q)


def apply_delta(T_cw: np.ndarray, phi: torch.Tensor, rho: torch.Tensor) -> np.ndarray:
    """The updated world-to-camera transform D T_cw, float64 [4, 4] (phi radians, rho metres; camera side)."""
    with torch.no_grad():
        D = np.eye(4)
        D[:3, :3] = rotmat_of_quat(quat_of_rotvec(phi.detach().double())).numpy()
        D[:3, 3] = rho.detach().double().numpy()
    return D @ np.asarray(T_cw, np.float64)


def camera_update_grad(T_cw: np.ndarray, means: torch.Tensor, quats: torch.Tensor, grad_means: torch.Tensor,
                       grad_quats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradient of a render's loss with respect to a camera-side update (phi, rho) at zero, from the gradients of
    a render at ``T_cw`` with respect to the world-frame Gaussians (no second render, no autograd graph).

    An update D of the camera is the rigid motion T_cw^-1 D T_cw of the whole scene at the fixed camera: the means
    move by R0^T (phi x x_c + rho) and every rotation is left-multiplied by the rotation R0^T phi. Hence, with
    g_c = R0 g_means: dL/drho = sum g_c, dL/dphi = sum x_c x g_c + R0 * 0.5 sum(-g_w v + w g_v + v x g_v) for
    quats (w, v) and their gradient (g_w, g_v). Same result as autograd through :func:`to_camera`, for the cost
    of two [N]-long matrix products.

    Args:
        T_cw: float64 [4, 4] world-to-camera pose the render used.
        means: [N, 3] world metres; quats: [N, 4] (w, x, y, z) as rendered (any norm: the motion keeps it).
        grad_means: [N, 3], grad_quats: [N, 4] the loss gradients with respect to them (None rows are not allowed).
    Returns:
        (dL/dphi float32 [3] per radian, dL/drho float32 [3] per metre).
    """
    with torch.no_grad():
        # the sums over Gaussians as two small matrix products: M = sum x g^T [3, 3], Q = sum q g_q^T [4, 4]
        M = (means.T @ grad_means).double().cpu().numpy()
        Q = (quats.T @ grad_quats).double().cpu().numpy()
        s = grad_means.sum(0).double().cpu().numpy()
    R0, t0 = np.asarray(T_cw[:3, :3], np.float64), np.asarray(T_cw[:3, 3], np.float64)
    g_rho = R0 @ s
    g_omega = 0.5 * (-Q[1:, 0] + Q[0, 1:] + _axial(Q[1:, 1:]))  # world-frame rotation of every Gaussian
    g_phi = R0 @ (_axial(M) + g_omega) + np.cross(t0, g_rho)  # sum x_c x g_c = R0 sum x x g + t0 x g_rho
    return torch.from_numpy(g_phi).float(), torch.from_numpy(g_rho).float()


def _axial(A: np.ndarray) -> np.ndarray:
    """sum a x b from A = sum a b^T [3, 3]: (A12 - A21, A20 - A02, A01 - A10)."""
    return np.array([A[1, 2] - A[2, 1], A[2, 0] - A[0, 2], A[0, 1] - A[1, 0]])
