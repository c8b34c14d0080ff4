"""The procedural generator: determinism, contract, and exact self-consistent ground truth."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from uq4r.data.sample import validate_sample
from uq4r.data.synthetic import CAMERA_MOTIONS, SyntheticDataset, SyntheticScene, sample_pairs
from uq4r.geometry import normalized_to_pixel, project, transform_points
from uq4r.registry import DATASETS


@pytest.fixture(scope="module")
def metric_samples():
    ds = SyntheticDataset(num_clips=3, num_views=4, height=40, width=48, num_queries=600, normalize=False, seed=3)
    return [(ds.scene(i), ds[i]) for i in range(len(ds))]


def test_registered_and_test_config_builds():
    ds = DATASETS.build(DATASETS.test_config("synthetic"))
    s = ds[0]
    validate_sample(s)
    assert s["images"].shape == (3, 3, 28, 28) and s["query_uv"].shape == (64, 2)
    assert len(ds) == 2


def test_deterministic_per_seed_and_distinct_across_clips():
    ds = SyntheticDataset(num_clips=2, num_views=3, height=24, width=24, num_queries=32, seed=5)
    a, b = ds[0], ds[0]
    for k, v in a.items():
        if torch.is_tensor(v):
            assert torch.equal(v, b[k]), k
    assert not torch.equal(a["images"], ds[1]["images"])
    other = SyntheticDataset(num_clips=1, num_views=3, height=24, width=24, num_queries=32, seed=6)[0]
    assert torch.equal(other["images"], ds[1]["images"])  # clip i of seed s == clip 0 of seed s+i


@pytest.mark.parametrize("motion", CAMERA_MOTIONS)
def test_any_t_any_size_and_camera_motions(motion):
    for T, H, W in [(1, 9, 13), (2, 14, 28)]:
        s = SyntheticDataset(num_clips=1, num_views=T, height=H, width=W, num_queries=17, camera_motion=motion)[0]
        validate_sample(s)
        assert s["images"].shape == (T, 3, H, W)
    sc = SyntheticScene(0, 4, 16, 16, camera_motion=motion)
    centres = sc.cam_c2w[:, :3, 3]
    moved = (centres - centres[0]).norm(dim=-1).max()
    turned = (sc.cam_c2w[:, :3, :3] - sc.cam_c2w[0, :3, :3]).abs().max()
    if motion == "static":
        assert moved < 1e-6 and turned < 1e-6
    elif motion == "pan":
        assert moved < 1e-6 and turned > 1e-3
    else:
        assert moved > 1e-2


def test_target_uv_is_projection_of_target_point(metric_samples):
    for _, s in metric_samples:
        H, W = s["images"].shape[-2:]
        m = s["query_valid"] & s["target_visible"]
        t = s["query_t"][m]
        cam = transform_points(s["extrinsics"][t], s["target_point"][m][:, None])
        uv, z = project(cam, s["intrinsics"][t], H, W)
        err_px = (normalized_to_pixel(uv[:, 0], H, W) - normalized_to_pixel(s["target_uv"][m], H, W)).norm(dim=-1)
        assert m.sum() > 100 and err_px.max() < 1e-3
        assert (z > 0).all()


def test_source_depth_and_flow_consistency(metric_samples):
    for _, s in metric_samples:
        H, W = s["images"].shape[-2:]
        m = s["query_valid"]
        src = s["query_s"][m]
        P_s = s["target_point"][m] - s["flow"][m]  # source-time position
        z = transform_points(s["extrinsics"][src], P_s[:, None])[:, 0, 2]
        px = normalized_to_pixel(s["query_uv"][m], H, W).round().long()  # queries sit at pixel centres
        d = s["depth"][src, px[:, 1], px[:, 0]]
        assert torch.allclose(d, z, rtol=1e-4, atol=1e-4)
        # the source point projects back onto the query in view s
        uv, _ = project(transform_points(s["extrinsics"][src], P_s[:, None]), s["intrinsics"][src], H, W)
        assert (uv[:, 0] - s["query_uv"][m]).abs().max() < 1e-4
        selfp = s["query_s"] == s["query_t"]
        assert (s["flow"][selfp] == 0).all() and torch.equal(s["target_uv"][selfp], s["query_uv"][selfp])
        assert s["target_visible"][selfp].all()
        assert torch.equal(s["dynamic"], (s["flow"].norm(dim=-1) > 0.02) & s["query_valid"])


def test_static_points_have_zero_flow_and_moving_ones_move(metric_samples):
    for scene, s in metric_samples:
        clip = scene.render()
        H, W = s["images"].shape[-2:]
        px = normalized_to_pixel(s["query_uv"], H, W).round().long()
        obj = clip.object_id[s["query_s"], px[:, 1], px[:, 0]]
        static = obj == 0
        assert s["flow"][static].abs().max() < 1e-5
        cross = (s["query_s"] != s["query_t"]) & ~static
        assert cross.any() and s["dynamic"][cross].float().mean() > 0.5


def test_visible_static_points_keep_their_colour(metric_samples):
    for _scene, s in metric_samples:
        img = s["images"]
        m = s["query_valid"] & s["target_visible"] & ~s["dynamic"] & (s["query_s"] != s["query_t"])

        def sample(views, uv, img=img):
            return F.grid_sample(img[views], uv[:, None, None], align_corners=False)[:, :, 0, 0]

        c_src = sample(s["query_s"][m], s["query_uv"][m])
        c_tgt = sample(s["query_t"][m], s["target_uv"][m])
        err = (c_src - c_tgt).abs().mean()
        wrong = (c_src - sample(s["query_t"][m], s["query_uv"][m].flip(0))).abs().mean()
        assert m.sum() > 50
        assert err < 0.06 and err < 0.35 * wrong, (err, wrong)


def test_occluded_targets_are_hidden_behind_something_nearer(metric_samples):
    hidden = []
    for _, s in metric_samples:
        H, W = s["images"].shape[-2:]
        inside = (s["target_uv"].abs() <= 1).all(-1) & s["query_valid"] & ~s["target_visible"]
        t = s["query_t"][inside]
        z = transform_points(s["extrinsics"][t], s["target_point"][inside][:, None])[:, 0, 2]
        px = normalized_to_pixel(s["target_uv"][inside], H, W).round().long()
        px[:, 0].clamp_(0, W - 1)
        px[:, 1].clamp_(0, H - 1)
        dmap = s["depth"][t, px[:, 1], px[:, 0]]
        hidden.append((dmap < z - 1e-3) | (z <= 0))
    hidden = torch.cat(hidden)
    # the depth map in front of an occluded target is nearer (pixel rounding at silhouettes aside)
    assert hidden.numel() >= 5 and hidden.float().mean() > 0.9


def test_dynamic_query_fraction_and_self_pairs():
    kw = dict(num_clips=1, num_views=6, height=48, width=48, num_queries=1200, normalize=False, seed=11, num_objects=2)
    ds_hi = SyntheticDataset(dynamic_query_fraction=0.8, self_pair_fraction=0.5, **kw)
    ds_lo = SyntheticDataset(dynamic_query_fraction=0.0, **kw)
    scene = ds_hi.scene(0)
    obj = scene.render().object_id

    def on_objects(s):
        px = normalized_to_pixel(s["query_uv"], 48, 48).round().long()
        return (obj[s["query_s"], px[:, 1], px[:, 0]] > 0).float().mean()

    hi, lo = ds_hi[0], ds_lo[0]
    assert on_objects(hi) > 0.6 and on_objects(lo) == 0
    pairs = torch.stack([hi["query_s"], hi["query_t"]], -1).unique(dim=0)
    assert len(pairs) == 6 and (pairs[:, 0] == pairs[:, 1]).sum() == 3


def test_sample_pairs_counts():
    g = torch.Generator().manual_seed(0)
    p = sample_pairs(8, 0.25, g)
    assert p.shape == (8, 2) and (p[:, 0] == p[:, 1]).sum() == 2
    assert len(p[p[:, 0] != p[:, 1]].unique(dim=0)) == 6  # cross pairs drawn without replacement
    assert torch.equal(sample_pairs(1, 0.0, g), torch.zeros(1, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="self_pair_fraction"):
        sample_pairs(3, 1.5, g)


def test_normalized_sample_records_scale():
    kw = dict(num_clips=1, num_views=3, height=24, width=24, num_queries=64, seed=2)
    metric, norm = SyntheticDataset(normalize=False, **kw)[0], SyntheticDataset(**kw)[0]
    validate_sample(norm)
    s = norm["scale"]
    assert float(metric["scale"]) == 1.0 and 1.0 < float(s) < 20.0
    assert torch.allclose(norm["target_point"] * s, metric["target_point"], atol=1e-5)
    assert torch.allclose(norm["depth"] * s, metric["depth"], rtol=1e-5)
    assert torch.equal(norm["dynamic"], metric["dynamic"])
    assert torch.allclose(norm["extrinsics"][:, :3, 3] * s, metric["extrinsics"][:, :3, 3], atol=1e-5)


def test_bad_options_raise():
    with pytest.raises(ValueError, match="camera_motion"):
        SyntheticDataset(camera_motion="spin")
    with pytest.raises(ValueError, match="dynamic_query_fraction"):
        SyntheticDataset(dynamic_query_fraction=2.0)
    with pytest.raises(ValueError, match="primitives"):
        SyntheticScene(0, 2, 8, 8, primitives=("torus",))


def test_object_speed_scales_the_motion():
    from uq4r.data.synthetic import SyntheticDataset

    def max_flow(speed):
        ds = SyntheticDataset(
            num_clips=1,
            num_views=3,
            height=28,
            width=28,
            num_queries=256,
            num_objects=2,
            object_speed=speed,
            normalize=False,
            seed=5,
        )
        s = ds[0]
        moving = s["flow"].norm(dim=-1)[s["query_valid"]]
        return moving.max().item()

    assert max_flow((0.3, 0.3)) > 2 * max_flow((0.05, 0.05))


def test_camera_mix_and_speed_leave_default_clips_unchanged():
    """The options draw from their own generator: a clip without them is bit-identical, with them it differs."""
    for seed in range(6):
        plain = SyntheticScene(seed, 3, 8, 8)
        same = SyntheticScene(seed, 3, 8, 8, camera_weights={}, camera_speed={})
        assert torch.equal(plain.cam_c2w, same.cam_c2w) and torch.equal(plain.obj_c, same.obj_c)
    kinds = {SyntheticScene(seed, 3, 8, 8).camera_motion for seed in range(12)}
    assert len(kinds) > 1
    for seed in range(12):  # every clip a dolly when only the dolly has weight
        assert SyntheticScene(seed, 3, 8, 8, camera_weights={"dolly": 1.0}).camera_motion == "dolly"


def test_camera_weights_set_the_mix():
    ds = SyntheticDataset(num_clips=300, num_views=2, height=4, width=4, camera_weights={"dolly": 3, "pan": 1})
    kinds = [ds.scene(i).camera_motion for i in range(len(ds))]
    assert set(kinds) == {"dolly", "pan"}
    assert 0.65 < kinds.count("dolly") / len(kinds) < 0.85  # 3:1 drawn, 0.75 expected


@pytest.mark.parametrize("kind", ["orbit", "dolly", "pan"])
def test_camera_speed_scales_each_kinds_motion(kind):
    """A factor range [f, f] multiplies the kind's per-view step (dolly: metres) or rate (orbit, pan: angle)."""

    def step(scene):
        E = scene.cam_c2w.double()
        rel = torch.linalg.inv(E[0]) @ E[1]
        angle = torch.arccos(((rel[:3, :3].diagonal().sum() - 1) / 2).clamp(-1, 1))
        return float(angle if kind == "pan" else rel[:3, 3].norm())

    base = SyntheticScene(11, 3, 8, 8, camera_motion=kind)
    fast = SyntheticScene(11, 3, 8, 8, camera_motion=kind, camera_speed={kind: [2.5, 2.5]})
    # the dolly and pan scale exactly; an orbit's chord 2 r sin(a / 2) scales with the angle a to within 1e-3
    assert step(fast) == pytest.approx(2.5 * step(base), rel=1e-3)
    other = "pan" if kind != "pan" else "dolly"
    assert torch.equal(
        SyntheticScene(11, 3, 8, 8, camera_motion=other, camera_speed={kind: [2.5, 2.5]}).cam_c2w,
        SyntheticScene(11, 3, 8, 8, camera_motion=other).cam_c2w,
    )


def test_bad_camera_mix_is_named():
    with pytest.raises(ValueError, match="camera_weights names one of"):
        SyntheticDataset(camera_weights={"spin": 1.0})
    with pytest.raises(ValueError, match="camera_speed one of"):
        SyntheticDataset(camera_speed={"static": [1, 2]})
    with pytest.raises(ValueError, match="positive sum"):
        SyntheticDataset(camera_weights={"orbit": 0.0})
    with pytest.raises(ValueError, match="not of 'pan'"):
        SyntheticDataset(camera_motion="pan", camera_weights={"dolly": 1.0})
    with pytest.raises(ValueError, match="not of 'orbit'"):
        SyntheticScene(0, 2, 4, 4, camera_motion="orbit", camera_weights={"dolly": 1.0})
    with pytest.raises(ValueError, match=r"camera_speed.dolly must be \[lo, hi\]"):
        SyntheticDataset(camera_speed={"dolly": [2.0, 1.0]})
