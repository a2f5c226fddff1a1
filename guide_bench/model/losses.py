"""GUIDE's training losses (docs/model.md, "What a step computes").

Per decoder layer, after Hungarian matching (``matching.py``):
- classification: sigmoid focal (alpha 0.25, gamma 2), weight 2, averaged over max(#pos, 1);
- regression: L1 on the 10-d target, weight 0.25, per-dim weights ``[2, 2, 2, 1, ...]``
  (traffic cones ``[2, 2, 2, 1, 1, 1, 0, 0, 1, 1]``);
- centerness: BCE to ``exp(-||d xyz||)``; yawness: Gaussian focal (alpha 2, gamma 4) to
  ``cos_sim(yaw) > 0``;
regression, quality and voxel terms only for matched queries whose max sigmoid > 0.05.
On the last Gaussian layer, the voxel loss: the Gaussians re-based on the matched GT centre,
splatted (``splat_torch``, exact convention) on a crop around the GT, clamped to [0, 0.999],
focal BCE against the GT instance's voxels, masked by the grid and mask_camera, averaged over
``#pos + 0.1 #neg`` voxels (negatives weighted 0.1), weight 0.1. Dense depth: L1 to the lidar
depth (clip 60 m, pixels with depth only), weight 0.2.

Normalisation is per micro-batch (not all-reduced over ranks), so DDP with gradient averaging
gives the same gradient as one process accumulating the same micro-batches.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from guide_bench.model.matching import box_weights, match_layer
from guide_bench.model.splat_torch import splat_probs

REG_WEIGHTS = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
REG_CLASS_WEIGHTS = {9: (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0)}


@dataclass(frozen=True)
class LossWeights:
    cls: float = 2.0
    box: float = 0.25
    cns: float = 1.0
    yns: float = 1.0
    vox: float = 0.1
    depth: float = 0.2
    cls_threshold_to_reg: float = 0.05
    vox_neg_weight: float = 0.1
    depth_clip: float = 60.0


def sigmoid_focal(logits, target, alpha=0.25, gamma=2.0):
    """Elementwise sigmoid focal loss (target in {0, 1})."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    pt = p * target + (1 - p) * (1 - target)
    w = alpha * target + (1 - alpha) * (1 - target)
    return w * (1 - pt).pow(gamma) * ce


def gaussian_focal(logits, target, alpha=2.0, gamma=4.0, eps=1e-12):
    """Elementwise Gaussian focal loss on sigmoid(logits) (CornerNet form)."""
    p = logits.sigmoid()
    pos = -(p + eps).log() * (1 - p).pow(alpha) * target.eq(1).float()
    neg = -(1 - p + eps).log() * p.pow(alpha) * (1 - target).pow(gamma)
    return pos + neg


def focal_bce(p, target, gamma=2.0):
    """Elementwise focal BCE on probabilities p (the splat's), target in {0, 1}."""
    ce = F.binary_cross_entropy(p, target, reduction="none")  # log clamped at -100 by torch
    pt = p * target + (1 - p) * (1 - target)
    return (1 - pt).pow(gamma) * ce


def layer_losses(layer, gts, matches, w: LossWeights, num_classes: int):
    """Classification, regression and quality losses of one decoder layer, and the mask of
    positives that get regression (per batch element: query idx, gt idx)."""
    cls, box, quality = layer["cls"], layer["box"], layer.get("quality")
    bsz = cls.shape[0]
    target = torch.zeros_like(cls)
    for b, (q, g) in enumerate(matches):
        if len(q):
            target[b, torch.as_tensor(q), gts[b]["labels"][torch.as_tensor(g)]] = 1.0
    num_pos = max(sum(len(q) for q, _ in matches), 1)
    loss_cls = sigmoid_focal(cls, target).sum() / num_pos
    reg_terms, cns_terms, yns_terms, pos = [], [], [], []
    for b, (q, g) in enumerate(matches):
        if not len(q):
            pos.append((q, g))
            continue
        qi, gi = torch.as_tensor(q), torch.as_tensor(g)
        keep = cls[b, qi].detach().sigmoid().max(-1).values > w.cls_threshold_to_reg
        qi, gi = qi[keep], gi[keep]
        pos.append((qi.numpy(), gi.numpy()))
        if not len(qi):
            continue
        gt_t = gts[b]["targets"][gi]
        pred = box[b, qi, :10]
        rw = box_weights(gts[b]["labels"][gi], REG_WEIGHTS, REG_CLASS_WEIGHTS)
        reg_terms.append(((pred - gt_t).abs() * rw).sum())
        if quality is not None:
            qual = quality[b, qi]
            cns_t = torch.exp(-(pred[:, :3].detach() - gt_t[:, :3]).norm(dim=-1))
            cns_terms.append(F.binary_cross_entropy_with_logits(qual[:, 0], cns_t, reduction="sum"))
            yns_t = (F.cosine_similarity(pred[:, 6:8].detach(), gt_t[:, 6:8], dim=-1) > 0).float()
            yns_terms.append(gaussian_focal(qual[:, 1], yns_t).sum())
    n_reg = max(sum(len(q) for q, _ in pos), 1)
    zero = cls.sum() * 0.0
    out = {"cls": w.cls * loss_cls,
           "box": w.box * (sum(reg_terms) / n_reg if reg_terms else zero)}
    if quality is not None:
        out["cns"] = w.cns * (sum(cns_terms) / n_reg if cns_terms else zero)
        out["yns"] = w.yns * (sum(yns_terms) / n_reg if yns_terms else zero)
    assert bsz == len(gts)
    return out, pos


def voxel_loss(layer, gts, pos, protocol, w: LossWeights):
    """Voxel focal loss of the Gaussian layer ``layer`` on its regression positives, splatted on
    the protocol's grid with its splat rules."""
    grid = protocol.grid
    terms, norm = [], 0.0
    for b, (q, g) in enumerate(pos):
        if not len(q):
            continue
        qi, gi = torch.as_tensor(q), torch.as_tensor(g)
        gt = gts[b]
        centre = layer["box"][b, qi, None, :3]
        means = layer["gs_mean"][b, qi] - centre + gt["targets"][gi, None, :3]  # re-based on the GT
        origin = gt["vox_origin"][gi].numpy()
        size = tuple(gt["vox_target"].shape[1:])
        p, inside = splat_probs(means, layer["gs_scale"][b, qi], layer["gs_quat"][b, qi], grid, origin, size,
                                protocol=protocol)
        p = p.clamp(0.0, 0.999)
        t = gt["vox_target"][gi].to(p.dtype)
        m = (inside & gt["vox_mask"][gi]).to(p.dtype)
        wv = m * (t + w.vox_neg_weight * (1 - t))
        terms.append((focal_bce(p, t) * wv).sum())
        norm += float(wv.sum())
    if not terms:
        return layer["gs_mean"].sum() * 0.0
    return w.vox * sum(terms) / max(norm, 1.0)


def _pool_depth(target, size):
    """Nearest-valid (min) depth of the target map pooled to ``size`` (0 = no depth)."""
    if tuple(target.shape[-2:]) == tuple(size):
        return target
    d = torch.where(target > 0, target, torch.full_like(target, float("inf")))
    d = -F.adaptive_max_pool2d(-d, size)
    return torch.where(torch.isfinite(d), d, torch.zeros_like(d))


def depth_loss(depths, depth_target, w: LossWeights):
    """L1 of each dense depth level to the lidar depth (B*6, 1, h, w); pixels with depth only."""
    target = depth_target.flatten(0, 1)[:, None].float()  # (B*6, 1, H0, W0)
    terms = []
    for d in depths:
        t = _pool_depth(target, d.shape[-2:]).clamp(max=w.depth_clip)
        m = t > 0
        if m.any():
            terms.append((d.clamp(max=w.depth_clip) - t).abs()[m].mean())
    if not terms:
        return sum(d.sum() for d in depths) * 0.0
    return w.depth * sum(terms) / len(terms)


def guide_loss(out, gts, protocol, depth_target=None, w: LossWeights | None = None,
               use_voxel: bool = True):
    """All terms of one forward: dict name -> scalar tensor (layer l terms are ``cls_l`` ...),
    plus ``total``. The classes are the protocol's detection classes, the voxel loss is on its grid."""
    w = w or LossWeights()
    num_classes = len(protocol.detection_classes)
    terms = {}
    gs_layers = [i for i, layer in enumerate(out["layers"]) if layer.get("gs_mean") is not None]
    last_pos = None
    for i, layer in enumerate(out["layers"]):
        matches = match_layer(layer["cls"], layer["box"], [g["labels"] for g in gts],
                              [g["targets"] for g in gts])
        lt, pos = layer_losses(layer, gts, matches, w, num_classes)
        for k, v in lt.items():
            terms[f"{k}_{i}"] = v
        if gs_layers and i == gs_layers[-1]:
            last_pos = pos
    if use_voxel and last_pos is not None:
        terms["vox"] = voxel_loss(out["layers"][gs_layers[-1]], gts, last_pos, protocol, w)
    if depth_target is not None and out.get("depth"):
        terms["depth"] = depth_loss(out["depth"], depth_target, w)
    terms["total"] = sum(terms.values())
    return terms
