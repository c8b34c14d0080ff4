"""Inference for users: ``Predictor`` (encode a clip once, answer every product from it) and ``uq4r predict``.

One concern per module:

- ``options``: ``PredictOptions`` (defaults, checks, the flow-grid stride rule);
- ``loading``: the model from a checkpoint (``uq4r.factory.load_model``), a config or a
  model, and the CPU threads a run gets;
- ``predictor``: ``Predictor`` (encode once; cameras, depth, tracks, flow, motion masks; plan
  and time estimate);
- ``frames``: reading a video / image folder (lazily, window by window: ``FrameSource``), the
  ``--frames`` slice, ``--intrinsics``;
- ``outputs``: predictions.npz, PLY clouds, pictures, written chunk by chunk (``PredictionWriter``);
- ``cli``: ``uq4r predict`` (also ``python -m uq4r.predict``).

Every name below was importable from the former single-file ``uq4r.predict`` and still is.
"""

from __future__ import annotations

from uq4r.predict.cli import main
from uq4r.predict.frames import (
    FrameSource,
    open_frames,
    parse_frame_slice,
    parse_intrinsics,
    read_input_frames,
    scale_intrinsics,
)
from uq4r.predict.loading import free_cpu_threads, load_predict_model
from uq4r.predict.options import PredictOptions
from uq4r.predict.outputs import PredictionWriter, write_outputs
from uq4r.predict.predictor import Predictor

__all__ = [
    "PredictOptions",
    "Predictor",
    "read_input_frames",
    "parse_frame_slice",
    "write_outputs",
    "main",
    "load_predict_model",
    "free_cpu_threads",
    "FrameSource",
    "open_frames",
    "parse_intrinsics",
    "scale_intrinsics",
    "PredictionWriter",
]
