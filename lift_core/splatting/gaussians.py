"""The Gaussian model: initialisation from a coloured point cloud, spherical-harmonics colour, and the standard 3DGS
PLY (62 float properties, what common splat viewers open) and .splat (32 bytes a splat) files.

Stored parameters are the optimiser's: means, quaternions (w, x, y, z, unnormalised), log-scales, opacity logits and
SH coefficients `sh [N, 16, 3]` (index 0 = DC; degree 3 always allocated, `sh_degree` says how many are in use).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lift_core.cameras import quat_wxyz_to_rotmat

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
         1.445305721320277, -0.5900435899266435)
PARAMS = ("means", "quats", "log_scales", "opacity_logits", "sh")   # the optimised tensors, in constructor order
PLY_PROPERTIES = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)]
                  + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


@dataclass
class Gaussians:
    means: torch.Tensor          # [N, 3]
    quats: torch.Tensor          # [N, 4] wxyz
    log_scales: torch.Tensor     # [N, 3]
    opacity_logits: torch.Tensor  # [N]
    sh: torch.Tensor             # [N, 16, 3]
    sh_degree: int = 0

    def __len__(self) -> int:
        return len(self.means)

    @property
    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    def colors(self, camera_centre: torch.Tensor) -> torch.Tensor:
        """RGB [N, 3] seen from `camera_centre` [3] (3DGS's SH evaluation: + 0.5, clamped at 0)."""
        return sh_to_rgb(self.sh, self.means - camera_centre, self.sh_degree)


def world_covariances(quats_wxyz, scales):
    """3D covariances R diag(s)^2 R^T [N, 3, 3] from rotations [N, 4] (w, x, y, z, any norm) and linear scales [N, 3]:
    numpy arrays, or torch tensors (differentiable), like `quat_wxyz_to_rotmat`."""
    M = quat_wxyz_to_rotmat(quats_wxyz) * scales[:, None, :]      # R S
    return M @ (M.transpose(1, 2) if isinstance(M, torch.Tensor) else M.transpose(0, 2, 1))


def rgb_to_sh_dc(rgb: torch.Tensor) -> torch.Tensor:
    """The DC coefficient that renders as `rgb` (in [0, 1]) from every direction."""
    return (rgb - 0.5) / SH_C0


def sh_to_rgb(sh: torch.Tensor, dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """Evaluate real SH coefficients sh [N, 16, 3] up to `degree` along dirs [N, 3] (normalised here)."""
    out = SH_C0 * sh[:, 0]
    if degree > 0:
        d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        x, y, z = d[:, 0:1], d[:, 1:2], d[:, 2:3]
        out = out - SH_C1 * y * sh[:, 1] + SH_C1 * z * sh[:, 2] - SH_C1 * x * sh[:, 3]
        if degree > 1:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            out = (out + SH_C2[0] * xy * sh[:, 4] + SH_C2[1] * yz * sh[:, 5] + SH_C2[2] * (2 * zz - xx - yy) * sh[:, 6]
                   + SH_C2[3] * xz * sh[:, 7] + SH_C2[4] * (xx - yy) * sh[:, 8])
            if degree > 2:
                out = (out + SH_C3[0] * y * (3 * xx - yy) * sh[:, 9] + SH_C3[1] * xy * z * sh[:, 10]
                       + SH_C3[2] * y * (4 * zz - xx - yy) * sh[:, 11] + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 12]
                       + SH_C3[4] * x * (4 * zz - xx - yy) * sh[:, 13] + SH_C3[5] * z * (xx - yy) * sh[:, 14]
                       + SH_C3[6] * x * (xx - 3 * yy) * sh[:, 15])
    return torch.clamp(out + 0.5, min=0.0)


def knn_mean_distance(points: torch.Tensor, k: int = 3, chunk: int = 256) -> torch.Tensor:
    """Root mean squared distance [M] of each point to its k nearest other points (exact, chunked)."""
    M = len(points)
    if M <= k:
        raise ValueError(f"need more than {k} points to initialise Gaussians, got {M}")
    out = torch.empty(M, dtype=points.dtype)
    for start in range(0, M, chunk):
        d2 = torch.cdist(points[start:start + chunk], points).pow(2)
        d2[torch.arange(len(d2)), torch.arange(start, start + len(d2))] = float("inf")
        out[start:start + chunk] = d2.topk(k, largest=False).values.mean(-1).sqrt()
    return out


def from_points(points: np.ndarray, colours: np.ndarray, initial_opacity: float = 0.1) -> Gaussians:
    """Initialise Gaussians at points [M, 3] with colours [M, 3] uint8 (3DGS: isotropic scale = RMS distance to the 3
    nearest neighbours, identity rotation, opacity 0.1, colour in the DC coefficient)."""
    p = torch.as_tensor(np.asarray(points), dtype=torch.float32)
    rgb = torch.as_tensor(np.asarray(colours), dtype=torch.float32) / 255.0
    scale = knn_mean_distance(p).clamp_min(1e-7)
    sh = torch.zeros(len(p), 16, 3)
    sh[:, 0] = rgb_to_sh_dc(rgb)
    quats = torch.zeros(len(p), 4)
    quats[:, 0] = 1.0
    logit = float(np.log(initial_opacity / (1 - initial_opacity)))
    return Gaussians(p, quats, torch.log(scale)[:, None].repeat(1, 3), torch.full((len(p),), logit), sh, 0)


def save_ply(gaussians: Gaussians, path: str | Path) -> None:
    """Write the standard 3DGS PLY: binary little endian, 62 float properties; opacity as logit, scales as log,
    quaternion w first, f_rest channel-major (all of R's 15 coefficients, then G's, then B's)."""
    g = gaussians
    N = len(g)
    rest = g.sh[:, 1:].detach().transpose(1, 2).reshape(N, 45)          # [N, 3, 15] -> channel-major
    data = torch.cat([g.means.detach(), torch.zeros(N, 3), g.sh[:, 0].detach(), rest, g.opacity_logits.detach()[:, None],
                      g.log_scales.detach(), g.quats.detach()], dim=1).numpy().astype("<f4")
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {N}\n" \
        + "".join(f"property float {name}\n" for name in PLY_PROPERTIES) + "end_header\n"
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(np.ascontiguousarray(data).tobytes())


def load_ply(path: str | Path, sh_degree: int = 3) -> Gaussians:
    """Read a 3DGS PLY written by `save_ply` or by the reference 3DGS code (same 62 properties, any order)."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    header = raw[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian 3DGS PLY files are supported")
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    names = [line.split()[2] for line in header if line.startswith("property float")]
    if sorted(names) != sorted(PLY_PROPERTIES):
        raise ValueError(f"{path}: not a 3DGS PLY (expected the 62 properties x..rot_3, got {len(names)})")
    data = np.frombuffer(raw[end + len(b"end_header\n"):], dtype="<f4", count=count * len(names)).reshape(count, -1)
    col = {name: i for i, name in enumerate(names)}

    def take(*keys):
        return torch.from_numpy(np.stack([data[:, col[k]] for k in keys], 1).copy())

    sh = torch.zeros(count, 16, 3)
    sh[:, 0] = take("f_dc_0", "f_dc_1", "f_dc_2")
    sh[:, 1:] = take(*[f"f_rest_{i}" for i in range(45)]).reshape(count, 3, 15).transpose(1, 2)
    return Gaussians(take("x", "y", "z"), take("rot_0", "rot_1", "rot_2", "rot_3"),
                     take("scale_0", "scale_1", "scale_2"), take("opacity")[:, 0], sh, sh_degree)


def save_splat(gaussians: Gaussians, path: str | Path) -> None:
    """Write the .splat format (32 bytes a splat: xyz float32, linear scales float32, RGBA uint8, quaternion wxyz as
    uint8 (q * 128 + 128)), most important splats (volume x opacity) first."""
    g = gaussians
    with torch.no_grad():
        order = torch.argsort(-(g.log_scales.sum(-1).exp() * g.opacities))
        rgba = torch.cat([SH_C0 * g.sh[:, 0] + 0.5, g.opacities[:, None]], 1)[order]
        q = g.quats[order] / g.quats[order].norm(dim=-1, keepdim=True)
        record = np.zeros(len(g), dtype=[("pos", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])
        record["pos"] = g.means[order].numpy()
        record["scale"] = g.scales[order].numpy()
        record["rgba"] = np.clip(np.round(rgba.numpy() * 255), 0, 255).astype(np.uint8)
        record["rot"] = np.clip(np.round(q.numpy() * 128 + 128), 0, 255).astype(np.uint8)
    Path(path).write_bytes(record.tobytes())
