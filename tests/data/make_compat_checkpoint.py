"""Provenance of ``compat_v0_1_0.ckpt``: written once by uq4r 0.1.0 (commit b0801d9), kept so that later
layouts are tested against a checkpoint the old code wrote. Not run by the tests; rerunning it with a newer
uq4r would defeat its purpose.

    OMP_NUM_THREADS=1 python tests/data/make_compat_checkpoint.py
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import torch

from uq4r.config import load_config
from uq4r.factory import load_model
from uq4r.lit.train import fit

HERE = Path(__file__).parent
OVERRIDES = [
    "model.dim=32",
    "model.decoder.num_blocks=1",
    "model.backbone.stem_dims=[8,8,16]",
    "model.backbone.embed_dim=32",
    "model.backbone.depth=2",
    "model.backbone.num_heads=2",
    "model.backbone.out_dim=32",
    "data.train.datasets.synthetic.height=56",
    "data.train.datasets.synthetic.width=56",
    "data.train.datasets.synthetic.num_views=3",
    "data.train.datasets.synthetic.num_queries=128",
    "train.uniform_depth_queries=128",
    "train.max_steps=2",
    "train.checkpoint_every=2",
    "train.warmup_steps=1",
    "train.log_every=1",
]


def main() -> None:
    torch.manual_seed(0)
    cfg = load_config("quickstart", OVERRIDES)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = fit(cfg, Path(tmp) / "run", progress=False)
        shutil.copy(ckpt, HERE / "compat_v0_1_0.ckpt")
    model = load_model(HERE / "compat_v0_1_0.ckpt").eval()
    g = torch.Generator().manual_seed(1)
    images = torch.rand(1, 3, 3, 56, 56, generator=g)
    uv = torch.rand(1, 64, 2, generator=g) * 55
    s = torch.zeros(1, 64, dtype=torch.long)
    t = torch.randint(0, 3, (1, 64), generator=g)
    with torch.no_grad():
        enc = model.encode(images)
        out = model.query(enc, uv, s, t)
    expected = {k: v for k, v in vars(out).items() if isinstance(v, torch.Tensor)}
    torch.save({"images": images, "uv": uv, "s": s, "t": t, "outputs": expected}, HERE / "compat_v0_1_0_io.pt")
    print(ckpt.name, sorted(expected))


if __name__ == "__main__":
    main()
