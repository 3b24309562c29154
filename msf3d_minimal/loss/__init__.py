"""loss subpackage: Hungarian matching and the DETR-style set loss of MSF3DDETR.

- `HungarianMatcher`: one-to-one assignment of queries to GT boxes (focal + L1 cost, scipy);
- `SetCriterion`: focal classification + weighted L1 regression over every decoder layer;
- `DistillationLoss` / `teacher_targets`: set-to-set distillation from a teacher's detections;
- `sigmoid_focal_loss`, `focal_cost`: the element-wise pieces.
"""

from msf3d_minimal.loss.criterion import SetCriterion
from msf3d_minimal.loss.distill import DistillationLoss, teacher_targets
from msf3d_minimal.loss.focal import focal_cost, sigmoid_focal_loss
from msf3d_minimal.loss.matcher import HungarianMatcher

__all__ = [
    "DistillationLoss",
    "HungarianMatcher",
    "SetCriterion",
    "focal_cost",
    "sigmoid_focal_loss",
    "teacher_targets",
]
