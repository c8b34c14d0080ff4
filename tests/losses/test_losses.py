"""Loss terms: hand-computed formulas, dataset overrides, the weighted total, bf16 and zero motion."""

from __future__ import annotations

import math
import re
from types import SimpleNamespace

import pytest
import torch
from omegaconf import OmegaConf

import uq4r
from uq4r.config import load_config
from uq4r.geometry import (
    encoding_to_extrinsics_intrinsics,
    extrinsics_intrinsics_to_encoding,
    invert_extrinsics,
    quaternion_xyzw_to_matrix,
)
from uq4r.losses.base import (
    LossValue,
    QuerySet,
    TotalLoss,
    confidence_weighted,
    discard_outliers,
    normalize_dataset_name,
)
from uq4r.losses.camera import CameraLoss, quaternion_multiply_xyzw
from uq4r.losses.confidence_l1 import DepthLoss, PointLoss, gather_source_depth
from uq4r.losses.correspondence import CorrespondenceLoss, robust_kernel
from uq4r.losses.flow import FlowDirectionLoss, FlowDisplacementLoss, FlowMagnitudeLoss, radial_log
from uq4r.model import QueryOutput
from uq4r.registry import FLOW_PARAMS, LOSSES

B, T, Q, H, W = 2, 3, 64, 28, 28


def paper_terms() -> tuple[dict, dict]:
    """(terms, outer) of the paper's objective, read from base.yaml (the one place the weights live)."""
    loss = load_config("base").loss
    return dict(OmegaConf.to_container(loss.terms)), dict(OmegaConf.to_container(loss.outer))


def paper_loss() -> TotalLoss:
    """The paper's final-model objective as base.yaml configures it."""
    return TotalLoss(*paper_terms())


def random_rotation(n: int) -> torch.Tensor:
    """n random rotation matrices (n, 3, 3)."""
    q = torch.randn(n, 4)
    return quaternion_xyzw_to_matrix(q / q.norm(dim=-1, keepdim=True))


def random_w2c(batch: int, views: int) -> torch.Tensor:
    """(batch, views, 4, 4) world-to-camera with view 0 = identity."""
    E = torch.eye(4).repeat(batch, views, 1, 1)
    E[:, 1:, :3, :3] = random_rotation(batch * (views - 1)).reshape(batch, views - 1, 3, 3)
    E[:, 1:, :3, 3] = torch.randn(batch, views - 1, 3) * 0.3
    return E


def fake_batch(dataset: list[str] | None = None) -> dict:
    """A collated batch of the sample contract with consistent random geometry."""
    g = torch.Generator().manual_seed(1)
    flow = torch.randn(B, Q, 3, generator=g) * 0.1
    flow[:, : Q // 2] = 0.0  # first half static
    K = torch.tensor([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]]).repeat(B, T, 1, 1)
    return {
        "images": torch.rand(B, T, 3, H, W, generator=g),
        "depth": 1.0 + torch.rand(B, T, H, W, generator=g),
        "depth_valid": torch.ones(B, T, H, W, dtype=torch.bool),
        "intrinsics": K,
        "extrinsics": random_w2c(B, T),
        "query_uv": torch.rand(B, Q, 2, generator=g) * 1.8 - 0.9,
        "query_s": torch.randint(0, T, (B, Q), generator=g),
        "query_t": torch.randint(0, T, (B, Q), generator=g),
        "target_uv": torch.rand(B, Q, 2, generator=g) * 1.8 - 0.9,
        "target_point": torch.randn(B, Q, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 2.0]),
        "flow": flow,
        "target_visible": torch.rand(B, Q, generator=g) > 0.3,
        "query_valid": torch.ones(B, Q, dtype=torch.bool),
        "dynamic": flow.norm(dim=-1) > 0.02,
        "scale": torch.ones(B),
        "dataset": dataset or ["synthetic", "synthetic"],
    }


def fake_output(batch: dict, noise: float = 0.05, param: str = "dir_mag") -> QueryOutput:
    """Predictions near the batch's ground truth, with raw entries as the model produces them."""
    g = torch.Generator().manual_seed(2)
    flow_raw = torch.randn(B, Q, FLOW_PARAMS.get(param).num_channels, generator=g)
    flow = FLOW_PARAMS.build(param)(flow_raw)
    depth_gt, _ = gather_source_depth(batch["depth"], batch["depth_valid"], batch["query_uv"], batch["query_s"])
    point_logit, depth_logit = torch.randn(B, Q, generator=g), torch.randn(B, Q, generator=g)
    return QueryOutput(
        point=batch["target_point"] + noise * torch.randn(B, Q, 3, generator=g),
        flow=flow["flow"],
        corr=batch["target_uv"] + noise * torch.randn(B, Q, 2, generator=g),
        point_conf=1 + point_logit.exp(),
        corr_conf=torch.randn(B, Q, 4, generator=g),
        depth=depth_gt * (1 + noise * torch.randn(B, Q, generator=g)).abs(),
        depth_conf=1 + depth_logit.exp(),
        raw={
            "point_conf_raw": point_logit,
            "depth_conf_raw": depth_logit,
            "flow_dir": flow["flow_dir"],
            "flow_mag": flow["flow_mag"],
        },
    )


def fake_enc(batch: dict, noise: float = 0.0, steps: int = 4) -> SimpleNamespace:
    """An EncodedClip stand-in whose cameras are the ground truth (+ noise)."""
    gt = extrinsics_intrinsics_to_encoding(batch["extrinsics"], batch["intrinsics"], H, W)
    cams = [gt + noise * torch.randn_like(gt) for _ in range(steps)]
    return SimpleNamespace(cameras=cams, image_size=(H, W))


# -- building blocks -------------------------------------------------------------------------
def test_radial_log_transform():
    x = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]])
    phi = radial_log(x)
    assert torch.allclose(phi[0], x[0] * math.log(6.0) / 5.0, atol=1e-6)
    assert torch.equal(phi[1], torch.zeros(3))
    # near zero phi is the identity (log(1 + n) / n -> 1); direction is always preserved
    assert torch.allclose(phi[2], x[2], rtol=1e-3)
    x.requires_grad_(True)
    radial_log(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_robust_kernel_values():
    e = torch.tensor([0.0, 1e-4, 1.0])
    rho = robust_kernel(e * e, alpha=0.5, scale=1e-4)
    assert rho[0].item() == pytest.approx(1e-2)  # c_s^alpha
    assert rho[1].item() == pytest.approx(1e-2 * 2**0.25)
    assert rho[2].item() == pytest.approx((1e-4) ** 0.5 * (1e8 + 1) ** 0.25, rel=1e-5)  # ~ sqrt(e)
    z = torch.zeros(2, requires_grad=True)
    robust_kernel((z * z).sum()).backward()
    assert torch.isfinite(z.grad).all()


def test_confidence_weighting_formula():
    r = torch.tensor([0.5, 0.5])
    z = torch.tensor([0.0, 1.0])
    val = confidence_weighted(r, z, 0.1)
    c = 1 + torch.exp(z)
    assert torch.allclose(val, r * c - 0.1 * torch.log(c))


def test_discard_outliers_threshold_and_top_percent():
    r = torch.rand(2, 2100) * 2.0
    valid = torch.ones_like(r, dtype=torch.bool)
    valid[1, 1000:] = False  # sample 1 keeps exactly 1000 valid -> no top-1% discard
    r[0, :50] = 5.0  # > 3: discarded
    r[1, :3] = 4.0
    keep = discard_outliers(r, valid, 3.0, 0.01, 1000)
    n0 = 2100 - 50
    assert keep[0].sum() == n0 - int(n0 * 0.01)
    assert not keep[0, :50].any()
    kept_max = r[0][keep[0]].max()
    dropped = r[0][~keep[0] & (r[0] <= 3)]
    assert (dropped >= kept_max).all()  # the largest ones went
    assert keep[1].sum() == 1000 - 3


def test_gather_source_depth_nearest_pixel():
    depth = torch.arange(B * T * H * W, dtype=torch.float32).reshape(B, T, H, W) + 1.0
    valid = torch.ones_like(depth, dtype=torch.bool)
    valid[1, 2, 5, 7] = False
    # pixel (x=7, y=5) of view 2, with a sub-pixel offset of 0.3 px, in both samples; one outside
    xy = torch.tensor([[7.3, 5.0 - 0.3], [-0.6, 3.0]])
    uv = ((xy + 0.5) / torch.tensor([W, H]) * 2 - 1)[None].expand(B, 2, 2)
    s = torch.tensor([[2, 0], [2, 0]])
    d, ok = gather_source_depth(depth, valid, uv, s)
    assert d[0, 0] == depth[0, 2, 5, 7]
    assert ok[0, 0] and not ok[1, 0]  # depth_valid is honoured
    assert not ok[:, 1].any()  # x = -0.6 rounds to -1: outside


# -- terms on hand-made cases ----------------------------------------------------------------
def test_depth_loss_hand_case():
    batch = fake_batch()
    out = fake_output(batch)
    gt, _ = gather_source_depth(batch["depth"], batch["depth_valid"], batch["query_uv"], batch["query_s"])
    out.depth = gt * 1.5
    out.raw["depth_conf_raw"] = torch.zeros(B, Q)
    val = DepthLoss()(out, None, batch)
    assert val.available.all()
    assert torch.allclose(val.per_sample, torch.full((B,), 0.5 * 2 - 0.1 * math.log(2)), atol=1e-5)
    # an invalid depth map leaves nothing to supervise: unavailable, 0, not NaN
    batch["depth_valid"][1] = False
    val = DepthLoss()(out, None, batch)
    assert val.available.tolist() == [True, False] and val.per_sample[1] == 0


def test_point_loss_hand_case_and_outlier():
    batch = fake_batch()
    batch["target_point"][..., 2] = 2.0
    out = fake_output(batch)
    out.point = batch["target_point"] + torch.tensor([0.1, -0.2, 0.3])
    out.raw["point_conf_raw"] = torch.zeros(B, Q)
    # one far outlier (r > 3) must be discarded entirely
    out.point[0, 0] = batch["target_point"][0, 0] + 100.0
    val = PointLoss()(out, None, batch)
    expected = 0.6 / 2.0 * 2 - 0.1 * math.log(2)
    assert torch.allclose(val.per_sample, torch.full((B,), expected), atol=1e-5)
    assert PointLoss().weight == 1.0 and PointLoss(weight=10.0).weight == 10.0  # weights come from the config


def test_former_raw_key_still_reads():
    """depth_conf_logit became depth_conf_raw (raw outputs are '<key>_raw'); the old name still reads both ways."""
    batch = fake_batch()
    out = fake_output(batch)
    with pytest.warns(DeprecationWarning, match="depth_conf_raw"):
        assert torch.equal(out.raw["depth_conf_logit"], out.raw["depth_conf_raw"])
    assert "depth_conf_logit" in out.raw and out.raw.get("depth_conf_logit") is out.raw["depth_conf_raw"]
    with pytest.warns(DeprecationWarning):
        old = QueryOutput(depth=out.depth, depth_conf=out.depth_conf, raw={"depth_conf_logit": torch.zeros(B, Q)})
    assert list(old.raw) == ["depth_conf_raw"]
    torch.testing.assert_close(
        DepthLoss()(old, None, batch).per_sample,
        DepthLoss()(
            QueryOutput(depth=out.depth, depth_conf=out.depth_conf, raw={"depth_conf_raw": torch.zeros(B, Q)}),
            None,
            batch,
        ).per_sample,
    )


def test_flow_displacement_alpha_balance():
    batch = fake_batch()
    out = fake_output(batch)
    gt = batch["flow"]
    dyn = batch["dynamic"]
    # static residual: pred 0.01 along x on static points; dynamic: pred = gt + 0.2 along y
    pred = gt.clone()
    pred[~dyn] = torch.tensor([0.01, 0.0, 0.0])
    pred[dyn] = gt[dyn] + torch.tensor([0.0, 0.2, 0.0])
    out.flow = pred
    term = FlowDisplacementLoss()
    res = (radial_log(pred) - radial_log(gt)).abs().sum(-1)
    l_d = torch.stack([res[b][dyn[b]].mean() for b in range(B)])
    l_s = torch.stack([res[b][~dyn[b]].mean() for b in range(B)])
    val = term(out, None, batch)
    assert torch.allclose(val.per_sample, 0.85 * l_d + 0.15 * l_s, atol=1e-6)
    # no moving points in sample 0: only the static mean counts (weight 1, not 0.15)
    batch["dynamic"][0] = False
    batch["flow"][0] = 0.0
    pred[0] = torch.tensor([0.01, 0.0, 0.0])
    val = term(out, None, batch)
    assert val.per_sample[0].item() == pytest.approx(
        radial_log(torch.tensor([0.01, 0.0, 0.0])).abs().sum().item(), rel=1e-5
    )
    # nothing valid: unavailable
    batch["query_valid"][1] = False
    val = term(out, None, batch)
    assert val.available.tolist() == [True, False] and val.per_sample[1] == 0


def test_flow_displacement_rejects_large_residuals():
    batch = fake_batch()
    batch["dynamic"][:] = False
    batch["flow"][:] = 0.0
    out = fake_output(batch)
    out.flow = torch.zeros(B, Q, 3)
    out.flow[:, 0] = torch.tensor([1e6, 0.0, 0.0])  # phi residual log(1 + 1e6) ~ 13.8 > 10
    val = FlowDisplacementLoss()(out, None, batch)
    assert torch.allclose(val.per_sample, torch.zeros(B), atol=1e-6)


@pytest.mark.parametrize("param", ["dir_mag", "cartesian"])
def test_flow_direction_formula(param):
    batch = fake_batch()
    out = fake_output(batch, param=param)
    dyn = batch["dynamic"]
    gt_dir = batch["flow"] / batch["flow"].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    direction, mag = out.raw["flow_dir"], out.raw["flow_mag"]
    expected = torch.stack(
        [
            (1 - (direction[b][dyn[b]] * gt_dir[b][dyn[b]]).sum(-1)).mean() + 2.0 * mag[b][~dyn[b]].mean()
            for b in range(B)
        ]
    )
    val = FlowDirectionLoss(lambda_stat=2.0)(out, None, batch)
    assert torch.allclose(val.per_sample, expected, atol=1e-6)
    # a perfect direction and zero static magnitude give (close to) zero for dir_mag's eps-normalization
    out.raw["flow_dir"] = gt_dir
    out.raw["flow_mag"] = torch.zeros(B, Q)
    assert torch.allclose(FlowDirectionLoss()(out, None, batch).per_sample, torch.zeros(B), atol=1e-6)


def test_flow_magnitude_is_log_l1_on_moving_queries_only():
    batch = fake_batch()
    out = fake_output(batch)
    dyn = batch["dynamic"] & batch["query_valid"]
    eps = 1e-3
    mag, true = out.raw["flow_mag"], batch["flow"].norm(dim=-1)
    err = (torch.log(mag + eps) - torch.log(true + eps)).abs()
    expected = torch.stack([err[b][dyn[b]].mean() for b in range(B)])
    val = FlowMagnitudeLoss(eps=eps)(out, None, batch)
    assert torch.allclose(val.per_sample, expected, atol=1e-6)
    # static queries do not count; the true size gives zero; half the size gives log 2 (signed log_ratio < 0)
    out.raw["flow_mag"] = torch.where(dyn, true, torch.full_like(true, 5.0))
    assert torch.allclose(FlowMagnitudeLoss(eps=eps)(out, None, batch).per_sample, torch.zeros(B), atol=1e-6)
    out.raw["flow_mag"] = (true + eps) / 2 - eps
    half = FlowMagnitudeLoss(eps=eps)(out, None, batch)
    assert torch.allclose(half.per_sample, torch.full((B,), math.log(2.0)), atol=1e-5)
    assert float(half.logs["log_ratio"]) == pytest.approx(-math.log(2.0), abs=1e-5)
    with pytest.raises(ValueError, match="eps"):
        FlowMagnitudeLoss(eps=0.0)


def test_correspondence_matching_occlusion_and_bce():
    batch = fake_batch()
    out = fake_output(batch)
    vis = batch["target_visible"]
    e = 0.01
    out.corr = batch["target_uv"] + torch.tensor([e, 0.0])
    out.corr_conf = torch.zeros(B, Q, 4)
    rho = robust_kernel(torch.tensor(e * e)).item()
    term = CorrespondenceLoss(precision="none", bce_weight=0.0)
    w = torch.where(vis, 1.0, 0.2)
    val = term(out, None, batch)
    assert torch.allclose(val.per_sample, w.mean(1) * rho, atol=1e-6)
    # BCE with zero logits is log 2 for both terms
    term = CorrespondenceLoss(precision="none", bce_weight=0.01)
    val2 = term(out, None, batch)
    assert torch.allclose(val2.per_sample - val.per_sample, torch.full((B,), 0.02 * math.log(2)), atol=1e-6)
    # 0.01 normalized = 0.14 px on a 28-px image: within one pixel for every visible query
    assert val2.logs["within_1px"].item() == 1.0
    # whitened precision with p = 1 + exp(0) = 2: rho(sqrt(2) e) - 0.1 log 2
    term = CorrespondenceLoss(bce_weight=0.0)
    val3 = term(out, None, batch)
    m = robust_kernel(torch.tensor(2 * e * e)).item() - 0.1 * math.log(2)
    assert torch.allclose(val3.per_sample, w.mean(1) * m, atol=1e-6)


def test_quaternion_product_matches_matrices():
    a, b = torch.randn(5, 4), torch.randn(5, 4)
    a, b = a / a.norm(dim=-1, keepdim=True), b / b.norm(dim=-1, keepdim=True)
    Rab = quaternion_xyzw_to_matrix(quaternion_multiply_xyzw(a, b))
    assert torch.allclose(Rab, quaternion_xyzw_to_matrix(a) @ quaternion_xyzw_to_matrix(b), atol=1e-5)


def test_camera_loss_zero_for_perfect_and_rigid_invariant():
    batch = fake_batch()
    term = CameraLoss()
    val = term(None, fake_enc(batch), batch)
    assert torch.allclose(val.per_sample, torch.zeros(B), atol=1e-5)
    # a global rigid change of world applied to the predictions leaves the loss unchanged
    enc = fake_enc(batch, noise=0.05)
    base = term(None, enc, batch).per_sample
    assert (base > 1e-3).all()
    G = torch.eye(4).repeat(B, 1, 1, 1)
    G[:, 0, :3, :3] = random_rotation(B)
    G[:, 0, :3, 3] = torch.randn(B, 3)
    moved = []
    for cam in enc.cameras:
        E, K = encoding_to_extrinsics_intrinsics(cam, H, W)
        enc_new = extrinsics_intrinsics_to_encoding(E @ invert_extrinsics(G), K, H, W)
        # keep the predicted quaternion scale (loss normalizes it) and the predicted FoVs exactly
        enc_new[..., 7:] = cam[..., 7:]
        moved.append(enc_new)
    rigid = term(None, SimpleNamespace(cameras=moved, image_size=(H, W)), batch).per_sample
    assert torch.allclose(rigid, base, atol=1e-4)


def test_camera_loss_parts_and_refinement_weights():
    batch = fake_batch()
    enc = fake_enc(batch)
    enc.cameras[1] = enc.cameras[1].clone()
    enc.cameras[1][..., 7] += 0.1  # fov_v off by 0.1 rad in step 1 of 4
    val = CameraLoss()(None, enc, batch)
    # FoV L1 = mean(|0.1|, 0) = 0.05, weight 0.5, step weight 0.6^2, averaged over 4 steps
    assert torch.allclose(val.per_sample, torch.full((B,), 0.5 * 0.05 * 0.36 / 4), atol=1e-6)
    enc = fake_enc(batch)
    dt = torch.tensor([0.3, 0.0, 0.0])
    enc.cameras[3] = enc.cameras[3].clone()
    enc.cameras[3][:, 2, :3] += dt  # view 2's translation off in the last step
    val = CameraLoss()(None, enc, batch)
    # ordered pairs (r, i), r != i, of E_i E_r^-1: (0,2) and (1,2) are off by dt, (2,0) and (2,1)
    # by -R_i R_2^T dt, (0,1) and (1,0) are exact
    R = batch["extrinsics"][..., :3, :3]
    errs = [dt.abs().mean(), dt.abs().mean()]
    expected = []
    for b in range(B):
        e = sum(errs) + sum((R[b, i] @ R[b, 2].T @ dt).abs().mean() for i in (0, 1))
        expected.append(e / 6 / 4)  # translation weight 1, step weight 1, mean over 4 steps
    assert torch.allclose(val.per_sample, torch.stack(expected), atol=1e-5)
    assert val.logs["fov_last"].item() == pytest.approx(0.0, abs=1e-6)
    assert val.logs["rotation_last"].item() == pytest.approx(0.0, abs=1e-5)


# -- the weighted total ----------------------------------------------------------------------
_PAPER_ROWS = {
    r"\mathcal L_d": "depth",
    r"\mathcal L_P": "point",
    r"\mathcal L_\Delta": "flow_displacement",
    "Direction/static": "flow_direction",
    r"\mathcal L_f": "correspondence",
    r"\mathcal L_\pi": "camera",
}


def _paper_loss_table(text: str) -> tuple[dict, dict]:
    """The supplementary's loss-weight table -> ({term: (default, {dataset: weight})}, {term: outer})."""
    body = text[text.index(r"\label{sec:supp-objectives}") :]
    body = body[body.index(r"\midrule") + len(r"\midrule") : body.index(r"\bottomrule")]
    table, outer = {}, {}
    for row in filter(None, (r.strip() for r in body.split("\\\\"))):
        label, default, overrides = (c.strip() for c in row.split("&"))
        key = next(v for k, v in _PAPER_ROWS.items() if k in label)
        per_dataset = {}
        for part in overrides.split(";"):
            if "outer multiplier" in part:
                outer[key] = float(re.search(r"\$([\d.]+)\$", part).group(1))
            elif ":" in part:
                names, value = part.split(":")
                for n in names.split("/"):
                    per_dataset[normalize_dataset_name(n)] = float(value.strip().strip("$"))
        table[key] = (float(default.strip("$")), per_dataset)
    return table, outer


def test_base_yaml_loss_weights_are_the_papers(shared_dir):
    """base.yaml is the one copy of the paper's weights: it must equal the supplementary's table."""
    paper = next(p for p in (shared_dir / "paper").iterdir() if "supp-objectives" in p.read_text(errors="ignore"))
    table, outer = _paper_loss_table(paper.read_text())
    terms, cfg_outer = paper_terms()
    assert set(table) == set(terms)
    for key, (default, per_dataset) in table.items():
        term = LOSSES.build(terms[key])
        assert term.weight == default, key
        assert term.overrides == per_dataset, key
    assert cfg_outer == outer == {"camera": 10.0}


def test_total_loss_overrides_by_dataset():
    batch = fake_batch(["Kubric-4D", "PointOdyssey"])
    out, enc = fake_output(batch), fake_enc(batch, noise=0.05)
    total_loss = paper_loss()
    total, logs = total_loss(out, enc, batch)
    corr = total_loss.terms["correspondence"](out, enc, batch)
    depth = total_loss.terms["depth"](out, enc, batch)
    assert logs["loss/correspondence/weighted"].item() == pytest.approx(5.0 * corr.per_sample[0].item() / B, rel=1e-5)
    assert logs["loss/depth/weighted"].item() == pytest.approx(depth.per_sample.sum().item() / B, rel=1e-5)
    assert logs["loss/correspondence"].item() == pytest.approx(corr.per_sample.mean().item(), rel=1e-5)
    cam = total_loss.terms["camera"](out, enc, batch)
    assert logs["loss/camera/weighted"].item() == pytest.approx(10.0 * cam.per_sample.mean().item(), rel=1e-5)
    parts = sum(v for k, v in logs.items() if k.endswith("/weighted"))
    assert total.item() == pytest.approx(parts.item(), rel=1e-5)
    assert logs["loss/total"].item() == pytest.approx(total.item())
    # DL3DV: depth 0, point 0.1 -> those contributions vanish / shrink; names are normalized
    batch["dataset"] = ["dl3dv", "DL3DV"]
    _, logs = total_loss(out, enc, batch)
    assert logs["loss/depth/weighted"].item() == 0.0
    point = total_loss.terms["point"](out, enc, batch)
    assert logs["loss/point/weighted"].item() == pytest.approx(0.1 * point.per_sample.mean().item(), rel=1e-5)


def test_total_loss_drop_term_and_unavailable_is_zero():
    batch = fake_batch()
    out, enc = fake_output(batch), fake_enc(batch)
    terms, outer = paper_terms()
    total_loss = TotalLoss(dict(terms, camera=None), outer)
    assert "camera" not in total_loss.terms
    _, logs = total_loss(out, enc, batch)
    assert not any(k.startswith("loss/camera") for k in logs)
    # no valid query and no valid depth anywhere: every query term is unavailable -> 0, not NaN
    batch["query_valid"][:] = False
    batch["depth_valid"][:] = False
    out.point.requires_grad_(True)
    total, logs = total_loss(out, enc, batch)
    assert total.item() == 0.0 and all(torch.isfinite(v) for v in logs.values())
    total.backward()
    assert torch.isfinite(out.point.grad).all()


def test_total_loss_config_errors():
    with pytest.raises(KeyError, match="Unknown loss"):
        TotalLoss({"depht": {}})
    with pytest.raises(KeyError, match="outer"):
        TotalLoss({"depth": {}}, {"camera": 10.0})
    with pytest.raises(TypeError, match="accepted arguments"):
        TotalLoss({"depth": {"wieght": 2.0}})
    with pytest.raises(KeyError, match="flow"):
        FlowDisplacementLoss()(QueryOutput(), None, fake_batch())
    batch = fake_batch()
    batch["query_valid"] = batch["query_valid"][:, :10]
    with pytest.raises(ValueError, match="query_valid"):
        PointLoss()(fake_output(fake_batch()), None, batch)


def test_loss_value_shape_check():
    with pytest.raises(ValueError):
        LossValue(torch.zeros(2, 1), torch.ones(2, 1, dtype=torch.bool))


# -- on the real tiny model ------------------------------------------------------------------
def _model_batch(model, batch):
    enc = model.encode(batch["images"])
    out = model.query(enc, batch["query_uv"], batch["query_s"], batch["query_t"])
    return enc, out


def test_bf16_autocast_finite_values_and_gradients():
    model = uq4r.create_model("uq4r_tiny", **{"decoder.num_blocks": 1})
    batch = fake_batch()
    total_loss = paper_loss()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        enc, out = _model_batch(model, batch)
        total, logs = total_loss(out, enc, batch)
    assert total.dtype == torch.float32 and torch.isfinite(total)
    assert all(torch.isfinite(v) for v in logs.values())
    total.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("param", ["dir_mag", "cartesian"])
def test_zero_motion_gradients_finite(param):
    model = uq4r.create_model("uq4r_tiny", **{"decoder.num_blocks": 1, "heads.flow.param.name": param})
    last = model.heads["flow"].mlp[-1]
    with torch.no_grad():  # raw flow outputs exactly 0: |flow| = 0, direction at its singular point
        last.weight.zero_()
        last.bias.zero_()
    batch = fake_batch()
    batch["flow"].zero_()
    batch["dynamic"].zero_()
    enc, out = _model_batch(model, batch)
    assert out.flow.abs().max() == 0
    total, _ = paper_loss()(out, enc, batch)
    total.backward()
    assert torch.isfinite(total)
    for name, p in model.named_parameters():
        if p.grad is not None:
            assert torch.isfinite(p.grad).all(), name
    if param == "dir_mag":
        # m = softplus(0) > 0 on static points: the static-magnitude term still pulls the flow head
        assert last.bias.grad[3].abs() > 0


# -- small-scale aids: scale-invariant log depth, extra query sets ------------------------------
def test_depth_silog_hand_case():
    from uq4r.losses.depth_silog import DepthSILogLoss

    batch = fake_batch()
    out = fake_output(batch)
    gt, _ = gather_source_depth(batch["depth"], batch["depth_valid"], batch["query_uv"], batch["query_s"])
    out.depth = gt * 2.0  # a pure scale error: g = log 2 everywhere
    g = math.log(2.0)
    assert torch.allclose(DepthSILogLoss(lam=1.0)(out, None, batch).per_sample, torch.zeros(B), atol=1e-6)
    assert torch.allclose(
        DepthSILogLoss(lam=0.5)(out, None, batch).per_sample, torch.full((B,), 0.5 * g * g), atol=1e-5
    )
    assert torch.allclose(DepthSILogLoss(lam=0.0)(out, None, batch).per_sample, torch.full((B,), g * g), atol=1e-5)
    with pytest.raises(ValueError, match="lam"):
        DepthSILogLoss(lam=2.0)


def test_total_loss_routes_terms_to_their_query_set():
    batch = fake_batch()
    out = fake_output(batch)
    other = fake_output(batch, noise=0.5)
    total = TotalLoss({"depth": {"name": "depth"}, "depth_uniform": {"name": "depth_silog", "queries": "uniform"}})
    assert total.query_sets() == {"uniform"}
    with pytest.raises(KeyError, match="uniform"):
        total(out, None, batch)
    _, logs_a = total(out, None, batch, [QuerySet("uniform", out, batch)])
    _, logs_b = total(out, None, batch, [QuerySet("uniform", other, batch)])
    assert logs_a["loss/depth"] == logs_b["loss/depth"]  # the sampled-set term ignores the extra set
    assert logs_a["loss/depth_uniform"] != logs_b["loss/depth_uniform"]
    with pytest.raises(ValueError, match="queries"):
        TotalLoss({"depth": {"name": "depth", "queries": ""}})


def test_an_extra_query_set_is_a_frozen_named_set_with_its_own_encoding():
    batch = fake_batch()
    out, other = fake_output(batch), fake_output(batch, noise=0.5)
    clip_enc, own_enc = SimpleNamespace(image_size=(8, 8)), SimpleNamespace(image_size=(4, 4))
    qs = QuerySet("uniform", out, batch)
    assert qs.term_args(clip_enc) == (out, clip_enc, batch)  # no encoding of its own: the clip's
    assert QuerySet("images", None, batch, own_enc).term_args(clip_enc)[1] is own_enc
    with pytest.raises(AttributeError):
        qs.out = other  # frozen
    total = TotalLoss({"depth_uniform": {"name": "depth_silog", "queries": "uniform"}})
    with pytest.raises(TypeError, match="must be a uq4r.losses.base.QuerySet, got tuple"):
        total(out, None, batch, [(out, batch)])
    with pytest.raises(ValueError, match="'uniform' is given twice"):
        total(out, None, batch, [qs, QuerySet("uniform", other, batch)])


def test_an_extra_set_with_k_samples_per_clip_is_averaged_back_to_the_clips():
    from uq4r.losses.base import LossValue, per_clip

    v = LossValue(torch.tensor([1.0, 3.0, 5.0, 100.0]), torch.tensor([True, True, True, False]))
    out = per_clip(v, 2)
    torch.testing.assert_close(out.per_sample, torch.tensor([2.0, 5.0]))  # clip 1's unavailable sample left out
    assert out.available.tolist() == [True, True]
    assert per_clip(v, 4) is v
    with pytest.raises(ValueError, match="multiple"):
        per_clip(v, 3)
