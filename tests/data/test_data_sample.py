"""The sample contract checker and the shared normalization."""

from __future__ import annotations

import pytest
import torch

from uq4r.data.sample import SAMPLE_KEYS, clip_scale, normalize_sample, validate_sample
from uq4r.data.synthetic import SyntheticDataset


@pytest.fixture(scope="module")
def sample():
    return SyntheticDataset(num_clips=1, num_views=2, height=14, width=14, num_queries=20, normalize=False)[0]


def test_valid_sample_passes_and_keys_are_the_contract(sample):
    validate_sample(sample)
    assert set(sample) == set(SAMPLE_KEYS)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda s: s.pop("flow"), "missing \\['flow'\\]"),
        (lambda s: s.update(extra=torch.zeros(1)), "unexpected \\['extra'\\]"),
        (lambda s: s.update(depth=s["depth"][:, :5]), "depth"),
        (lambda s: s.update(query_s=s["query_s"].int()), "dtype"),
        (lambda s: s.update(flow=s["flow"][:-1]), "Q="),
        (lambda s: s.update(target_point=s["target_point"] * float("nan")), "NaN"),
        (lambda s: s.update(images=s["images"] * 2 + 0.5), "\\[0, 1\\]"),
        (lambda s: s.update(query_t=s["query_t"] + 5), "query_t"),
        (lambda s: s.update(extrinsics=s["extrinsics"].flip(0) * 2), "identity"),
        (lambda s: s.update(dataset=3), "str"),
    ],
)
def test_wrong_samples_raise(sample, mutate, match):
    s = dict(sample)
    mutate(s)
    with pytest.raises(ValueError, match=match):
        validate_sample(s)


def test_clip_scale_is_mean_distance_of_valid_points():
    depth = torch.full((2, 3, 3), 2.0)
    valid = torch.zeros(2, 3, 3, dtype=torch.bool)
    valid[0, 1, 1] = True  # the principal point: the point (0, 0, 2)
    valid[1, 1, 1] = True
    K = torch.tensor([[1.0, 0, 1], [0, 1.0, 1], [0, 0, 1]]).expand(2, 3, 3)
    E = torch.eye(4).repeat(2, 1, 1)
    E[1, 2, 3] = -2.0  # view 1 is 2 m further forward: its point is (0, 0, 4) in view 0
    assert torch.isclose(clip_scale(depth, valid, K, E), torch.tensor(3.0))
    assert torch.isclose(
        clip_scale(depth, valid & False, K, E, fallback=torch.tensor([[0.0, 3, 4]])), torch.tensor(5.0)
    )


def test_normalize_is_idempotent(sample):
    n1 = normalize_sample(sample)
    n2 = normalize_sample(n1)
    assert n2 is n1 and float(n1["scale"]) != 1.0
