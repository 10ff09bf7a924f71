"""Farthest point sampling in torch, bit-identical to the NumPy runtime (``mempose.geometry.fps``).

One definition everywhere (the exported encoder takes the indices as inputs, so training and the
runtime must agree exactly):

* points rounded to float32, promoted to float64;
* squared distance ``dx*dx + dy*dy + dz*dz`` summed left to right;
* start at index 0, then repeatedly take the point with the largest min-distance to the selected
  set, ties to the lowest index (``torch.argmax`` returns the first maximum);
* the selected indices are returned sorted ascending.

Once all distinct locations are taken every min-distance is 0 and index 0 is picked for each
remaining step, so a cloud with U < npoint distinct locations yields its U first-picked indices plus
``npoint - U`` extra zeros (which lead the sorted output).

Deliberate difference from the pointnet2 CUDA kernel AG-Pose ran: that kernel never selects a
point with ``|p|^2 <= 1e-3`` (within about 3.2 cm of the origin of the centred cloud) and breaks
ties across GPU threads in its own order. This definition has neither quirk.

Used in training when the data loader does not supply indices. The step loop is a Python loop over
a static ``npoint``: it traces into an unrolled graph, so do not export it; the exported encoder
takes the chain as inputs instead.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from mempose.conventions import FPS_NPOINTS

__all__ = ["farthest_point_sample", "fps_index_chain"]


@torch.no_grad()
def farthest_point_sample(points: Tensor, npoint: int) -> Tensor:
    """Canonical farthest point sampling, batched.

    Args:
        points: (B, N, 3) coordinates, any float dtype (rounded to float32 first), any device.
        npoint: indices per cloud; may exceed the number of distinct points (extra slots are 0).

    Returns:
        (B, npoint) int64 indices into N, sorted ascending, on ``points.device``.
    """
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, N, 3), got {tuple(points.shape)}")
    if int(npoint) != npoint or npoint < 1:
        raise ValueError(f"npoint must be a positive integer, got {npoint!r}")
    coords = points.detach().to(torch.float32).to(torch.float64)
    batch, num_points, _ = coords.shape
    xs, ys, zs = coords.unbind(dim=-1)  # (B, N) each
    min_sq = torch.full(
        (batch, num_points), float("inf"), dtype=torch.float64, device=points.device
    )
    current = torch.zeros(batch, 1, dtype=torch.int64, device=points.device)
    selected = [current]
    for _ in range(int(npoint) - 1):
        dx = xs - xs.gather(1, current)
        dy = ys - ys.gather(1, current)
        dz = zs - zs.gather(1, current)
        sq = dx * dx + dy * dy + dz * dz
        min_sq = torch.minimum(min_sq, sq)
        current = min_sq.argmax(dim=1, keepdim=True)
        selected.append(current)
    return torch.cat(selected, dim=1).sort(dim=1).values


@torch.no_grad()
def fps_index_chain(points: Tensor, npoints: Sequence[int] = FPS_NPOINTS) -> list[Tensor]:
    """Index chain for the PointNet++ set-abstraction levels.

    ``chain[0]`` samples ``npoints[0]`` of the input points; ``chain[l]`` samples ``npoints[l]`` of
    the level l-1 points taken in their sorted order, i.e. it indexes the previous level.

    Args:
        points: (B, N, 3) coordinates (rounded to float32 first).
        npoints: points per level, default ``conventions.FPS_NPOINTS`` (512, 256, 128, 64).

    Returns:
        list of (B, npoints[l]) int64 tensors.
    """
    level_points = points.detach().to(torch.float32)
    chain: list[Tensor] = []
    for npoint in npoints:
        idx = farthest_point_sample(level_points, npoint)
        chain.append(idx)
        level_points = level_points.gather(1, idx.unsqueeze(-1).expand(-1, -1, 3))
    return chain
