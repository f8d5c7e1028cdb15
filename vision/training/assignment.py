"""Label assignment for the detector's training: who gets an anchor point two boxes both claim.

ultralytics trains the head with the task-aligned assigner (TAL; Feng et al., "TOOD", ICCV
2021): each ground-truth box takes its ``topk`` best-aligned anchor points among those whose
centre lies inside it, and an anchor point claimed by two boxes goes to the box its current
predicted box overlaps most. Our tool tips are small boxes that lie inside a peg's box (jaws on
the ring's wall, a ring carried) or over a pole's, and poles lie inside the boxes of the rings
on them: there the larger box, which the network already predicts well, wins the contested
points, and they are trained as "not a tool" (resp. "not a pole") inside the small box
(``benchmarks/probe_tool_assignment.py``: tips touching another class keep 77 % of their
candidate points, clear ones all; poles 74 %).

FCOS (Tian et al., ICCV 2019, section 3.1) gives such an ambiguous point to the box of
*minimal area*, the one that has no other points to learn from. :class:`SmallestBoxAssigner`
is TAL with that rule for the contests, nothing else changed (candidates, top-k, targets).
``asap train detector --assign smallest`` trains with it; the saved weights are ordinary
ultralytics weights (the assigner is training-only state, never pickled).
"""

from __future__ import annotations

ASSIGNERS = ("tal", "smallest")


def check_assigner(name: str) -> None:
    """ValueError naming the choices unless ``name`` is one of :data:`ASSIGNERS`."""
    if name not in ASSIGNERS:
        raise ValueError(f"unknown assigner {name!r}; choose one of {', '.join(ASSIGNERS)}")


def smallest_box_assigner():
    """The class :class:`SmallestBoxAssigner` (built on ultralytics' TAL, imported here, offline)."""
    from vision.ultralytics_env import import_ultralytics

    import_ultralytics()
    import torch
    from ultralytics.utils.tal import TaskAlignedAssigner

    class SmallestBoxAssigner(TaskAlignedAssigner):
        """TAL whose contested anchor points go to the claiming box of least area (FCOS's rule)."""

        def _forward(self, pd_scores, pd_bboxes, anc_points, gt_labels, gt_bboxes, mask_gt, **extra):
            # gt_bboxes: (b, n_max_boxes, 4) xyxy px; the contests below need their areas
            wh = (gt_bboxes[..., 2:] - gt_bboxes[..., :2]).clamp(min=0)
            self._gt_area = wh[..., 0] * wh[..., 1]                      # (b, n_max_boxes)
            return super()._forward(pd_scores, pd_bboxes, anc_points, gt_labels, gt_bboxes, mask_gt, **extra)

        def select_highest_overlaps(self, mask_pos, overlaps, n_max_boxes, align_metric):
            """mask_pos (b, n_max_boxes, h*w) 0/1 -> (target_gt_idx (b, h*w), fg_mask (b, h*w),
            mask_pos with each anchor point kept by one box at most: where several claim it, the
            one of least area (ties: the lower index)."""
            claimed = mask_pos.sum(-2)                                  # (b, h*w) claims per point
            area = self._gt_area.unsqueeze(-1).expand_as(mask_pos)      # (b, n_max_boxes, h*w)
            key = torch.where(mask_pos.bool(), -area, torch.full_like(area, -torch.inf))
            winner = key.argmax(1)                                      # (b, h*w): least area among claimants
            only_winner = torch.zeros_like(mask_pos)
            only_winner.scatter_(1, winner.unsqueeze(1), 1)
            contested = (claimed > 1).unsqueeze(1).expand_as(mask_pos)
            mask_pos = torch.where(contested, only_winner, mask_pos)
            fg_mask, target_gt_idx = mask_pos.max(-2)
            return target_gt_idx, fg_mask, mask_pos

    return SmallestBoxAssigner


def install_assigner(model, name: str) -> None:
    """Give ``model`` (an ultralytics DetectionModel, being trained) a loss whose assigner is
    ``name`` (:data:`ASSIGNERS`; ``tal``: leave ultralytics' own). The new assigner keeps the old
    one's settings (top-k, alpha, beta, strides)."""
    check_assigner(name)
    if name == "tal":
        return
    model.criterion = model.init_criterion()
    old = model.criterion.assigner
    if old.topk2 != old.topk:       # TAL's second top-k filter, which the override leaves out
        raise NotImplementedError(f"the {name!r} assigner has no second top-k (topk2 {old.topk2} != topk {old.topk})")
    model.criterion.assigner = smallest_box_assigner()(topk=old.topk, num_classes=old.num_classes, alpha=old.alpha,
                                                       beta=old.beta, stride=old.stride, eps=old.eps,
                                                       topk2=old.topk2)
