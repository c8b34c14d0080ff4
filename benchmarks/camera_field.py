"""How much of the camera's motion the camera head's input field holds, per camera motion and view.

    python benchmarks/camera_field.py CKPT [--clips-per-kind N] [--json PATH] [--markdown PATH]

The camera head with ``match_motion`` reads the matcher's view-0 -> view-t displacement field
(``MatchMotion.field``). On the held-out clips of ``camera_kinds.py`` this script compares that
field with the exact field of the static scene at the same cells (view 0's true depth moved by the
true relative pose), and asks how well any readout could do with it: per view, a robust weighted
least-squares solve of the instantaneous motion ``u = A(x) w + rho(x) B(x) t`` (rho the inverse
depth) gives the rotation and translation direction

* from the exact field and the true depth (the solve's own error: near 0),
* from the matcher's field and the true depth (what the field allows with perfect depth),
* from the matcher's field and the model's dense depth (what the model's own outputs allow).

Columns: the field's median error in pixels (median over cells, mean over clips), its gain (least-squares
slope of the matched on the exact displacement: 1 is unbiased, below 1 shrunk towards zero), and the
solves' rotation error (deg) and translation-direction error (deg, sign-blind, as camera AUC) of the
last view. Moving objects are part of every cell set; the median and the solve's Cauchy weights keep
them from dominating.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine_info, markdown_table  # noqa: E402
from camera_kinds import KINDS, balanced_clips  # noqa: E402

from uq4r.decoders.position import token_centres  # noqa: E402
from uq4r.factory import load_model  # noqa: E402
from uq4r.geometry import invert_extrinsics, normalized_to_pixel, project, transform_points  # noqa: E402


def _camera_rays(cen: Tensor, K: Tensor, size: tuple[int, int]) -> Tensor:
    """Normalized uv (N, 2) of cell centres, K (3, 3), (H, W) -> their rays (N, 3) at z = 1 in the camera."""
    px = normalized_to_pixel(cen, *size)
    return torch.cat([(px - K[:2, 2]) / K.diagonal()[:2], torch.ones_like(px[:, :1])], -1)


def exact_field(clip: dict[str, Any], h: int, w: int) -> tuple[Tensor, Tensor]:
    """Clip -> (exact static-scene displacement (T, h*w, 2) in normalized uv of view 0's cells, true depth (h*w,))."""
    size = (int(clip["images"].shape[-2]), int(clip["images"].shape[-1]))
    depth = torch.nn.functional.adaptive_avg_pool2d(clip["depth"][:1].double()[None], (h, w))[0, 0].flatten()
    K = clip["intrinsics"][0].double()
    cen = token_centres(h, w).double()
    E = clip["extrinsics"].double()
    rel = E @ invert_extrinsics(E[0])  # (T, 4, 4) view 0 -> view t
    points = transform_points(rel, (_camera_rays(cen, K, size) * depth[:, None]).expand(len(E), -1, 3))
    uv, _ = project(points, K.expand(len(E), 3, 3), *size)
    return uv - cen, depth


def solve_motion(
    disp: Tensor, weight: Tensor, inv_depth: Tensor, K: Tensor, size: tuple[int, int], iters: int = 3
) -> Tensor:
    """disp (V, N, 2) normalized uv, weight (V, N), inv_depth (N,), K (3, 3) -> (V, 6) rotation vector, translation.

    Small-motion model of a point moved by ``P' = P + w x P + t``; Cauchy re-weighting (``iters`` rounds)
    against the cells of moving objects. Batched over views.
    """
    H, W = size
    h = w = int(math.isqrt(disp.shape[1]))
    x, y, _ = _camera_rays(token_centres(h, w).double(), K, size).unbind(-1)
    rho, zero = inv_depth.double(), torch.zeros_like(x)
    A = torch.cat(
        [
            torch.stack([-x * y, 1 + x * x, -y, rho, zero, -x * rho], -1),
            torch.stack([-(1 + y * y), x * y, x, zero, rho, -y * rho], -1),
        ]
    )  # (2N, 6)
    b = torch.cat([disp[..., 0] * 0.5 * W / K[0, 0], disp[..., 1] * 0.5 * H / K[1, 1]], 1).double()  # (V, 2N)
    base = weight.double().repeat(1, 2).clamp_min(1e-3)
    wt = base
    for _ in range(iters + 1):  # a few re-weighting rounds, each a batched solve over views
        sq = wt.sqrt()[..., None]
        sol = torch.linalg.lstsq(A[None] * sq, (b[..., None] * sq)).solution[..., 0]  # (V, 6)
        r = (sol @ A.T - b).abs()
        s = 1.5 * r.median(dim=1, keepdim=True).values + 1e-9
        wt = base / (1 + (r / s) ** 2)
    return sol


def _angle_errors(sol: Tensor, rel: Tensor) -> tuple[float, float]:
    """Solved (6,) and true relative pose (4, 4) -> (rotation error deg, sign-blind translation-direction error deg)."""
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle

    rot = rotation_matrix_to_axis_angle(rel[None, :3, :3])[0]
    r_err = math.degrees(float((sol[:3] - rot).norm()))
    t, tt = sol[3:], rel[:3, 3]
    if float(tt.norm()) < 1e-9:
        return r_err, math.nan
    cos = abs(float(t @ tt)) / (float(t.norm() * tt.norm()) + 1e-12)
    return r_err, math.degrees(math.acos(min(1.0, cos)))


def measure(ckpt: Path, per_kind: int = 8) -> dict[str, dict[str, float]]:
    """Checkpoint -> {"<kind>|view <t>": field error, gain and the three solves' errors (means over clips)}."""
    model = load_model(str(ckpt)).eval()
    mm = getattr(model.camera_head, "match_motion", None)
    if mm is None or model.matcher is None:
        raise SystemExit(
            f"{ckpt}: the camera head has no match_motion (model.camera_head.match_motion), nothing to measure"
        )
    acc: dict[str, dict[str, list[float]]] = {}
    for clip in balanced_clips(per_kind):
        images = clip["images"][None].float()
        with torch.no_grad():
            enc = model.encode(images)  # one encoding: the matcher's keys and the dense depth both come from it
            inputs = model._camera_match_inputs(enc.pyramid, enc.match)
            field = mm.field(inputs["match_keys"], inputs["match_scale"])[0].double()  # (T, N, 3)
            dense = enc.dense["depth"][0, :1].double()  # (1, h2, w2)
        h, w = inputs["match_keys"].shape[2:4]
        exact, depth = exact_field(clip, h, w)
        pred_depth = torch.nn.functional.adaptive_avg_pool2d(dense[None], (h, w))[0, 0].flatten()
        K = clip["intrinsics"][0].double()
        size = tuple(clip["images"].shape[-2:])
        T = exact.shape[0]
        E = clip["extrinsics"].double()
        rel = E @ invert_extrinsics(E[0])
        ones = torch.ones(T - 1, h * w, dtype=torch.float64)
        solves = {
            "exact field, true depth": solve_motion(exact[1:], ones, 1 / depth, K, size),
            "field, true depth": solve_motion(field[1:, :, :2], field[1:, :, 2], 1 / depth, K, size),
            "field, model depth": solve_motion(
                field[1:, :, :2], field[1:, :, 2], 1 / pred_depth.clamp_min(1e-6), K, size
            ),
        }
        px = torch.tensor([size[1] / 2, size[0] / 2], dtype=torch.float64)
        for t in range(1, T):
            row = acc.setdefault(f"{clip['camera_motion']}|view {t}", {})
            d, e = field[t, :, :2], exact[t]
            row.setdefault("field err px", []).append(float(((d - e) * px).norm(dim=-1).median()))
            gain = float((d * e).sum() / (e * e).sum().clamp_min(1e-12)) if float((e * e).sum()) > 1e-10 else math.nan
            row.setdefault("gain", []).append(gain)
            for name, sol in solves.items():
                r_err, t_err = _angle_errors(sol[t - 1], rel[t])
                row.setdefault(f"rot err {name}", []).append(r_err)
                row.setdefault(f"dir err {name}", []).append(t_err)
    out: dict[str, dict[str, float]] = {}
    for key, row in acc.items():
        out[key] = {}
        for col, vals in row.items():
            fin = [v for v in vals if math.isfinite(v)]
            out[key][col] = sum(fin) / len(fin) if fin else math.nan
    return out


COLUMNS = [
    "field err px",
    "gain",
    "rot err exact field, true depth",
    "rot err field, true depth",
    "rot err field, model depth",
    "dir err exact field, true depth",
    "dir err field, true depth",
    "dir err field, model depth",
]


def main(argv: list[str] | None = None) -> int:
    """Print the table; --json / --markdown write it."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--clips-per-kind", type=int, default=8, help="orbits, dollies and pans each (static: half)")
    ap.add_argument("--json")
    ap.add_argument("--markdown")
    args = ap.parse_args(argv)
    if not args.checkpoint.is_file():
        ap.error(f"no checkpoint file {args.checkpoint}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = measure(args.checkpoint, args.clips_per_kind)
    order = [f"{k}|view {t}" for k in KINDS for t in range(1, 4) if f"{k}|view {t}" in rows]
    res = {"machine": machine_info(torch.device("cpu")), "checkpoint": str(args.checkpoint), "rows": rows}
    md = (
        f"# The camera head's input field: `{args.checkpoint}`\n\n`python benchmarks/camera_field.py "
        f"{args.checkpoint} --clips-per-kind {args.clips_per_kind}` on {res['machine'].get('cpu', 'cpu')}.\n\n"
        + markdown_table(
            ["kind, view"] + COLUMNS,
            [[k.replace("|", ", ")] + [rows[k].get(c, math.nan) for c in COLUMNS] for k in order],
        )
    )
    return emit(res, md, args.json, args.markdown)


if __name__ == "__main__":
    raise SystemExit(main())
