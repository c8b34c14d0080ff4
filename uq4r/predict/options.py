"""``PredictOptions``: every setting of ``Predictor`` / ``uq4r predict``, with checks and the flow-grid rule."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from uq4r.geometry.motion import MOVING_THRESHOLD_M
from uq4r.runtime.precision import PRECISIONS

__all__ = [
    "PredictOptions",
    "DEFAULT_FLOW_POINTS",
    "DEFAULT_DEPTH_POINTS",
    "LONG_INPUT_MAX_SIDE",
    "LONG_INPUT_DEPTH_POINTS",
    "stride_for_points",
]

# Flow / motion-mask grid points per frame when no stride is given: ~1/16 of a 434 x 350 frame
# (stride 4), so flow stays a small part of a CPU run (its cost: docs/predict.md).
DEFAULT_FLOW_POINTS = 10_000
# Depth grid points per frame when no depth stride is given: every pixel of frames up to ~224 x 224,
# stride 2 at 504 x 378, because per-pixel depth queries dominate a full-size run (docs/predict.md);
# the depth maps written stay full size (bilinear between grid points).
DEFAULT_DEPTH_POINTS = 50_000
# Inputs longer than one window (docs/predict.md, "Long videos"): --max-side when none is given,
# and depth queries per frame when neither --depth-points nor --depth-stride is (stride 2 at 252 x 196)
LONG_INPUT_MAX_SIDE = 252
LONG_INPUT_DEPTH_POINTS = 12_500


def stride_for_points(image_size: tuple[int, int], points: int) -> int:
    """Smallest pixel stride whose grid over ``image_size`` (H, W) has at most ``points`` points."""
    H, W = image_size
    st = max(1, math.floor(math.sqrt(H * W / points)))
    while math.ceil(H / st) * math.ceil(W / st) > points:
        st += 1
    return st


@dataclass
class PredictOptions:
    """Prediction settings (config section ``predict:``; every field is also a keyword of Predictor)."""

    track_grid: int = 16  # N: an N x N grid of tracked points
    track_source: int = 0  # source frame of the tracks
    flow_stride: int | None = None  # pixel stride of the flow / motion-mask grid; None: from flow_points
    flow_points: int = DEFAULT_FLOW_POINTS  # flow grid points per frame that set the stride when flow_stride is None
    depth_stride: int | None = None  # pixel stride of the depth queries; None: from depth_points
    depth_points: int = DEFAULT_DEPTH_POINTS  # depth queries per frame that set the stride when depth_stride is None
    memory_budget_mb: float = 4096.0  # decoding memory (kept encoding + one chunk's working set)
    metres_per_unit: float = 1.0  # assumed metres per model unit for the motion threshold
    motion_threshold_m: float = MOVING_THRESHOLD_M
    visibility_threshold: float = 0.5  # on sigmoid(visibility logit)
    window: int = 32  # frames per window; longer inputs run in overlapping windows
    window_overlap: int = 8
    conf_percentile: float = 30.0  # point clouds drop this lowest percentile of depth confidence
    max_fused_points: int = 2_000_000
    fps: float = 10.0  # of the track video
    precision: str = "auto"  # auto | fp32 | bf16 (uq4r.runtime.precision)

    def __post_init__(self) -> None:
        if self.track_grid < 1:
            raise ValueError(f"track_grid must be >= 1, got {self.track_grid}")
        if self.flow_stride is not None and self.flow_stride < 1:
            raise ValueError(f"flow_stride must be >= 1, got {self.flow_stride}")
        if self.flow_points < 1:
            raise ValueError(f"flow_points must be >= 1, got {self.flow_points}")
        if self.depth_stride is not None and self.depth_stride < 1:
            raise ValueError(f"depth_stride must be >= 1, got {self.depth_stride}")
        if self.depth_points < 1:
            raise ValueError(f"depth_points must be >= 1, got {self.depth_points}")
        if not self.memory_budget_mb > 0:
            raise ValueError(f"memory_budget_mb must be positive, got {self.memory_budget_mb}")
        if not self.metres_per_unit > 0 or not self.motion_threshold_m > 0:
            raise ValueError("metres_per_unit and motion_threshold_m must be positive")
        if self.window < 2:
            raise ValueError(f"window must be >= 2 frames, got {self.window}")
        if not 1 <= self.window_overlap < self.window:
            raise ValueError(f"window_overlap must lie in [1, window={self.window}), got {self.window_overlap}")
        if not 0 <= self.conf_percentile < 100:
            raise ValueError(f"conf_percentile must lie in [0, 100), got {self.conf_percentile}")
        if str(self.precision).lower() not in PRECISIONS:
            raise ValueError(f"unknown precision '{self.precision}'; choose one of {', '.join(PRECISIONS)}")

    def stride_for(self, image_size: tuple[int, int]) -> int:
        """Flow-grid stride for frames of ``image_size`` (H, W): ``flow_stride``, else the smallest stride
        whose grid has at most ``flow_points`` points per frame (depends on the frame size only, so
        every window of a long video gets the same grid)."""
        if self.flow_stride is not None:
            return int(self.flow_stride)
        return stride_for_points(image_size, self.flow_points)

    def depth_stride_for(self, image_size: tuple[int, int]) -> int:
        """Depth-query stride for frames of ``image_size`` (H, W): ``depth_stride``, else the smallest stride
        whose grid has at most ``depth_points`` points per frame (the maps are upsampled to (H, W))."""
        if self.depth_stride is not None:
            return int(self.depth_stride)
        return stride_for_points(image_size, self.depth_points)

    @classmethod
    def merged(cls, *sources: Mapping[str, Any] | None) -> PredictOptions:
        """Defaults updated by each mapping in turn; unknown keys raise KeyError naming the valid ones."""
        valid = {f.name for f in fields(cls)}
        kw: dict[str, Any] = {}
        for src in sources:
            for k, v in dict(src or {}).items():
                if k not in valid:
                    raise KeyError(f"unknown predict option '{k}'; valid options: {sorted(valid)}")
                if v is not None:
                    kw[k] = v
        return cls(**kw)
