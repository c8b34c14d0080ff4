"""Data throughput vs one tiny-model training step (prints JSON).

    python benchmarks/data.py [--repeats 5] [--threads 1]

Measures clips/s of the synthetic generator (T=8, 128x128, 2048 queries), of the full sampler
with augmentation (generator + kornia photometric/blur/JPEG), and -- when ``uq4r.create_model``
imports -- the time of one training step of ``uq4r_tiny`` (T=8, 126x126 = nearest multiple of
14, 2048 queries, forward + L1 proxy loss + backward + AdamW step). Data runs single-threaded by
default, as in a DataLoader worker; the ratio is step time / clip time and must be >= 10.
Best-of-``repeats`` timings (the figures are noisy on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def _best(fn, repeats: int) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    """Run the benchmark and print a JSON report."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="torch threads for the data timings")
    ap.add_argument("--step-threads", type=int, default=None, help="torch threads for the training step")
    args = ap.parse_args()
    from uq4r.data.synthetic import SyntheticDataset

    report: dict = {"threads": args.threads}
    torch.set_num_threads(args.threads)
    kw = dict(num_clips=10_000, num_views=8, height=128, width=128, num_queries=2048)
    gen = SyntheticDataset(**kw)
    aug = SyntheticDataset(augment=True, **kw)
    counter = iter(range(10**9))
    t_gen = _best(lambda: gen[next(counter)], args.repeats)
    t_aug = _best(lambda: aug[next(counter)], args.repeats)
    report.update(
        generator_ms=round(t_gen * 1e3, 1),
        generator_clips_per_s=round(1 / t_gen, 2),
        sampler_aug_ms=round(t_aug * 1e3, 1),
        sampler_aug_clips_per_s=round(1 / t_aug, 2),
    )
    try:
        from uq4r.factory import create_model
    except ImportError as e:
        report["train_step"] = f"skipped: uq4r.create_model does not import yet ({e})"
    else:
        torch.set_num_threads(args.step_threads or 2)
        model = create_model("uq4r_tiny")
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        s = SyntheticDataset(**{**kw, "height": 126, "width": 126})[0]
        images = s["images"][None]
        uv, qs, qt = s["query_uv"][None], s["query_s"][None], s["query_t"][None]

        def step() -> None:
            opt.zero_grad(set_to_none=True)
            out = model.query(model.encode(images), uv, qs, qt)
            loss = (
                (out.point - s["target_point"][None]).abs().mean()
                + (out.flow - s["flow"][None]).abs().mean()
                + (out.corr - s["target_uv"][None]).abs().mean()
            )
            loss.backward()
            opt.step()

        t_step = _best(step, max(2, args.repeats // 2))
        report.update(
            train_step_ms=round(t_step * 1e3, 1),
            step_threads=torch.get_num_threads(),
            ratio_step_over_generator=round(t_step / t_gen, 1),
            ratio_step_over_sampler_aug=round(t_step / t_aug, 1),
        )
        report["data_fast_enough"] = bool(t_step / t_aug >= 10)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
