"""The decoding settings of ``sct-core predict`` (:class:`DecodeConfig`), apart from the decoder so that the command
line can be built from them without loading torch."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class DecodeConfig:
    """How ``sct-core predict`` turns the network's output into boxes: peaks, NMS, voting, the refit to the scan and
    the looks at the scan. Each field is an option of ``sct-core predict`` of the same name (``--vote-radius-m``),
    its docstring the option's help; ``predict.json`` records every field. docs/method.md, "Inference", gives each
    one's measured effect."""

    score_threshold: float = 0.1
    """Smallest confidence kept, in [0, 1]."""
    max_boxes: int = 100
    """Peaks kept per frame before NMS, highest first, 1..10000."""
    nms_iou: float = 0.25
    """BEV IoU above which the lower-scored of two boxes is dropped, in [0, 1]."""
    vote_radius_m: float = 1.0
    """Box voting: pixels whose predicted centre lies this close (BEV, metres, 0..10) to a kept box's vote for it;
    0 turns voting off."""
    support: bool = True
    """Score each peak by its confidence times s / (1 + s), s the confidence-weighted count of pixels predicting a
    centre near its own (predict.box_support): a box few pixels agree on lies beside an object."""
    support_radius_m: float = 1.0
    """Metres: pixels whose predicted centre lies this close (BEV) to a peak's support it (--support)."""
    refine: bool = True
    """Refit each kept box to the scan's candidate points about it (predict.refine_boxes): the
    network finds the objects, the points place them. Not in the paper."""
    refine_iou: float = 0.1
    """A refitted box replaces the network's only if their BEV IoU is at least this, in [0, 1]."""
    refit_nms_iou: float = 0.1
    """With --refine: rotated NMS again after the refit, at this BEV IoU (1 keeps every box); two peaks are often
    refitted onto the same points."""
    flip: bool = True
    """Test-time flip: decode the mean of the network's outputs for the BEV image and its mirror in velo y (two
    passes; needs a grid symmetric in y). Not in the paper."""
    turns_deg: tuple[float, ...] = ()
    """More looks: the scan also turned about the sensor by each of these angles (degrees, each non-zero within
    +-45, e.g. 5 -5), each with its mirror under --flip; the mean of every look is decoded."""
    long_boxes: bool = True
    """With --refine: a box whose cluster of scan points is a vehicle longer than the largest anchor (a truck) is
    refitted to the whole cluster (predict.extend_boxes)."""
    long_lw_m: tuple[float, float] = (13.0, 3.2)
    """The largest (length, width) in metres of such an extended box (--long-boxes)."""

    def __post_init__(self) -> None:
        # Checked once, here, whether the settings come from the command line or from code; each message names the
        # field and its option of `sct-core predict`.
        for name in ("score_threshold", "nms_iou", "refine_iou", "refit_nms_iou"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name} ({_option(name)}) must be in [0, 1], got {value}")
        if not (math.isfinite(self.vote_radius_m) and 0.0 <= self.vote_radius_m <= 10.0):
            raise ValueError(f"vote_radius_m (--vote-radius-m) must be in [0, 10] metres, got {self.vote_radius_m}")
        if isinstance(self.max_boxes, bool) or not 1 <= self.max_boxes <= 10000:
            raise ValueError(f"max_boxes (--max-boxes) must be in [1, 10000], got {self.max_boxes}")
        for a in self.turns_deg:
            if not (math.isfinite(a) and 0.0 < abs(a) <= 45.0):
                raise ValueError(
                    f"turns_deg (--turns-deg): each turn must be non-zero and within +-45 degrees, not {a}"
                )
        if not (len(self.long_lw_m) == 2 and all(math.isfinite(v) and v > 0.0 for v in self.long_lw_m)):
            raise ValueError(
                f"long_lw_m (--long-lw-m) must be a positive (length, width) in metres, got {self.long_lw_m}"
            )
        if not (math.isfinite(self.support_radius_m) and self.support_radius_m > 0.0):
            raise ValueError(
                f"support_radius_m (--support-radius-m) must be positive (metres), got {self.support_radius_m}"
            )


def _option(field: str) -> str:
    """The ``sct-core predict`` option of a DecodeConfig field."""
    return "--" + field.replace("_", "-")
