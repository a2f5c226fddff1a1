"""Hungarian matching of queries to GT boxes (docs/model.md, "What a step computes"), one decoder
layer at a time.

Cost of query i for GT j: ``2 * focal(i, c_j) + 0.25 * sum_d |pred_d - gt_d| * w_d`` on the
10-d target ``[x, y, z, log l, log w, log h, sin yaw, cos yaw, vx, vy]`` with
``w = [2, 2, 2, .5, .5, .5, 0, 0, 0, 0]`` (traffic cones ``[2, 2, 2, 1, 1, 1, 0, 0, 1, 1]``).
Non-finite costs become 1e8 (so scipy never sees them); no GT means every query is background.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

COST_CLS_WEIGHT = 2.0
COST_BOX_WEIGHT = 0.25
COST_BOX_WEIGHTS = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0)
# Per class overrides of the box weights (class index in GUIDE order -> weights).
CLASS_BOX_WEIGHTS = {9: (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0)}  # traffic_cone
FOCAL_ALPHA, FOCAL_GAMMA = 0.25, 2.0
BAD_COST = 1e8


def box_weights(labels: torch.Tensor, base=COST_BOX_WEIGHTS, overrides=CLASS_BOX_WEIGHTS) -> torch.Tensor:
    """(M, 10) per-GT weights: ``base`` with the class overrides."""
    w = torch.tensor(base, dtype=torch.float32, device=labels.device).expand(len(labels), -1).clone()
    for c, cw in overrides.items():
        w[labels == c] = torch.tensor(cw, dtype=torch.float32, device=labels.device)
    return w


def focal_cost(logits: torch.Tensor, labels: torch.Tensor, alpha=FOCAL_ALPHA,
               gamma=FOCAL_GAMMA) -> torch.Tensor:
    """(N, M) focal classification cost of predicting GT class labels[j] with query i."""
    p = logits.sigmoid()
    eps = 1e-12
    neg = -(1 - p + eps).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + eps).log() * alpha * (1 - p).pow(gamma)
    return pos[:, labels] - neg[:, labels]


def match_cost(logits, boxes, gt_labels, gt_targets) -> torch.Tensor:
    """(N, M) cost; logits (N, C), boxes (N, >=10) decoded state, gt_targets (M, 10)."""
    cls = focal_cost(logits.float(), gt_labels)
    w = box_weights(gt_labels)
    d = (boxes[:, None, :10].float() - gt_targets[None, :, :10].float()).abs()
    reg = (d * w[None]).sum(-1)
    return COST_CLS_WEIGHT * cls + COST_BOX_WEIGHT * reg


def hungarian(cost: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Query and GT indices of the minimum-cost assignment (NaN/inf costs -> 1e8)."""
    c = cost.detach().cpu().double().numpy()
    if c.shape[1] == 0 or c.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    c = np.where(np.isfinite(c), c, BAD_COST)
    q, g = linear_sum_assignment(c)
    return q.astype(np.int64), g.astype(np.int64)


@torch.no_grad()
def match_layer(logits, boxes, gt_labels, gt_targets):
    """Per batch element, (query idx, gt idx) of one decoder layer's assignment.

    logits (B, N, C), boxes (B, N, 11); gt_labels / gt_targets lists of (M_b,) / (M_b, 10).
    """
    out = []
    for b in range(logits.shape[0]):
        if len(gt_labels[b]) == 0:
            out.append((np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)))
            continue
        out.append(hungarian(match_cost(logits[b], boxes[b], gt_labels[b], gt_targets[b])))
    return out
