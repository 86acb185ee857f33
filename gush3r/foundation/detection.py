"""The human branch's non-learned steps: detection, localisation, head patch, track ids.

All follow Human3R's inference path (``forward_recurrent_lighter``): a 3x3 max-pool NMS on
the DINOv2 cells' scores and a threshold; the head position ``((col, row) + 0.5 + offset) * p``
in padded-MHMR pixels; its CUT3R patch after undoing the padding; and identities by matching
the new human tokens H'_t against the kept ones with log-space Sinkhorn and a dustbin.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


def nms(scores: Tensor, kernel: int = 3) -> Tensor:
    """Keep local maxima (ties kept). scores ``(B, 1, h, w)`` -> same shape, others zeroed."""
    pad = (kernel - 1) // 2 if kernel not in (2, 4) else kernel // 2
    hmax = F.max_pool2d(scores, (kernel, kernel), stride=1, padding=pad)
    hmax = hmax[:, :, : scores.shape[2], : scores.shape[3]]
    return scores * (hmax == scores).float()


@dataclass
class Detections:
    """Detected humans of a batch of images, in row-major cell order per image.

    Attributes:
        image: ``(K,)`` int64 image index of each detection.
        row, col: ``(K,)`` int64 DINOv2 cell.
        score: ``(K,)`` score after NMS.
    """

    image: Tensor
    row: Tensor
    col: Tensor
    score: Tensor

    def __len__(self) -> int:
        return int(self.image.numel())


def detect(scores_nms: Tensor, threshold: float) -> Detections:
    """Threshold NMS'd scores ``(B, h, w, 1)``."""
    b, r, c, _ = torch.where(scores_nms >= threshold)
    return Detections(image=b, row=r, col=c, score=scores_nms[b, r, c, 0])


def head_location(row: Tensor, col: Tensor, offset: Tensor, patch: int) -> Tensor:
    """``(K, 2)`` head position (x, y) in padded-MHMR pixels: ``((col, row) + 0.5 + offset) p``."""
    loc = torch.stack((col, row), dim=-1)
    return (loc + 0.5 + offset) * patch


def mhmr_to_image(uv: Tensor, res: int, height: int, width: int) -> Tensor:
    """Padded-MHMR pixels (square ``res``) -> pixels of the ``height x width`` image (clamped
    to the image)."""
    m = max(height, width)
    out = uv * (m / res)
    offset = torch.tensor([(m - width) // 2, (m - height) // 2], dtype=uv.dtype, device=uv.device)
    out = out - offset
    return torch.stack((out[..., 0].clamp(0, width - 1), out[..., 1].clamp(0, height - 1)), -1)


def head_patch(uv_image: Tensor, patch: int) -> tuple[Tensor, Tensor]:
    """CUT3R patch (row, col) containing each image position ``(K, 2)`` (x, y)."""
    cell = torch.div(uv_image, patch, rounding_mode="floor").to(torch.int64)
    return cell[..., 1], cell[..., 0]


def log_optimal_transport(scores: Tensor, alpha: float, iters: int) -> Tensor:
    """Log-space Sinkhorn with a dustbin row and column (SuperGlue's formulation).

    Args:
        scores: ``(B, m, n)`` similarity.
        alpha: dustbin score.

    Returns:
        ``(B, m + 1, n + 1)`` log assignment, scaled by ``m + n``.
    """
    b, m, n = scores.shape
    one = scores.new_tensor(1.0)
    ms, ns = m * one, n * one
    a = scores.new_tensor(alpha)
    couplings = torch.cat([torch.cat([scores, a.expand(b, m, 1)], -1),
                           torch.cat([a.expand(b, 1, n), a.expand(b, 1, 1)], -1)], 1)
    norm = -(ms + ns).log()
    log_mu = torch.cat([norm.expand(m), ns.log()[None] + norm])[None].expand(b, -1)
    log_nu = torch.cat([norm.expand(n), ms.log()[None] + norm])[None].expand(b, -1)
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(couplings + v.unsqueeze(1), dim=2)
        v = log_nu - torch.logsumexp(couplings + u.unsqueeze(2), dim=1)
    return couplings + u.unsqueeze(2) + v.unsqueeze(1) - norm


@dataclass(frozen=True)
class TrackMemory:
    """Kept human tokens and their ids (Human3R's tracker).

    Attributes:
        tokens: ``(1, T, C)`` H' tokens of the last sighting of each kept track.
        ids: ``(1, T)`` int64 track ids.
        max_id: largest id given so far (-1 before any).
    """

    tokens: Tensor | None = None
    ids: Tensor | None = None
    max_id: int = -1


def assign_ids(memory: TrackMemory, tokens: Tensor, *, dustbin: float = -10.0, iters: int = 20,
               threshold: float = 0.2) -> tuple[Tensor, TrackMemory, Tensor | None]:
    """Give each new human token an id and update the memory.

    Args:
        memory: kept tracks.
        tokens: ``(1, K, C)`` this frame's H' tokens, K >= 1.

    Returns:
        ``(1, K)`` ids, the new memory (this frame's tokens first, then unmatched old ones),
        and the log assignment ``(1, T + 1, K + 1)`` (None on the first frame with humans).
    """
    K = tokens.shape[1]
    tokens = tokens.detach()
    if memory.tokens is None:
        ids = torch.arange(K, device=tokens.device)[None]
        return ids, TrackMemory(tokens.clone(), ids.clone(), K - 1), None
    last_tk, last_id = memory.tokens, memory.ids
    # float32 (cdist has no bfloat16 kernel, and the Sinkhorn wants the precision)
    cost = -torch.cdist(last_tk.float(), tokens.float(), p=2)
    log_assign = log_optimal_transport(cost, dustbin, iters)
    matches = log_assign[:, :-1, :-1]
    max0, max1 = matches.max(2), matches.max(1)
    ind0, ind1 = max0.indices, max1.indices
    mutual0 = torch.arange(ind0.shape[1], device=tokens.device)[None] == ind1.gather(1, ind0)
    mutual1 = torch.arange(ind1.shape[1], device=tokens.device)[None] == ind0.gather(1, ind1)
    zero = matches.new_tensor(0)
    mscores0 = torch.where(mutual0, max0.values.exp(), zero)
    valid0 = mutual0 & (mscores0 > threshold)
    valid1 = mutual1 & valid0.gather(1, ind1)
    ids = ind1.new_full(ind1.shape, -1)
    if bool(valid1.any()):
        ids[valid1] = last_id.gather(1, ind1[valid1][None]).flatten()
    max_id = memory.max_id
    n_new = int((~valid1).sum())
    if n_new:
        ids[~valid1] = torch.arange(max_id + 1, max_id + 1 + n_new, device=tokens.device)
        max_id += n_new
    if bool((~valid0).any()):
        new_ids = torch.cat((ids, last_id[~valid0][None]), dim=1)
        new_tk = torch.cat((tokens, last_tk[~valid0][None]), dim=1)
    else:
        new_ids, new_tk = ids.clone(), tokens.clone()
    return ids, TrackMemory(new_tk, new_ids, max_id), log_assign
