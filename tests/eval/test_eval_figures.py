"""The prediction-vs-truth figure of a held-out clip is drawn and readable."""

from __future__ import annotations

import numpy as np

import uq4r
from uq4r.data.synthetic import SyntheticScene
from uq4r.eval.figures import comparison_figure
from uq4r.eval.protocols import synthetic_eval_clips


def test_comparison_figure_writes_a_large_png(tmp_path):
    import matplotlib.image as mpimg

    clip = synthetic_eval_clips(num_clips=1, num_views=3, height=28, width=28, num_tracks=16)[0]
    model = uq4r.create_model("uq4r_tiny", **{"backbone.depth": 4, "backbone.out_layers": [0, 1, 2, 3]})
    path = comparison_figure(model, clip, tmp_path / "cmp.png", scene=SyntheticScene(clip["seed"], 3, 28, 28))
    img = mpimg.imread(path)
    assert img.shape[0] >= 900 and img.shape[1] >= 900  # panels of ~240 px, not 28 px thumbnails
    assert np.asarray(img).std() > 0.05
