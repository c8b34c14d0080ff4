"""Procedural dynamic scenes with exact ground truth (dataset ``synthetic``).

A scene is the inside of a textured room box plus 1..K rigidly moving textured objects
(ellipsoids -- spheres included --, boxes, capped cylinders), seen by a moving pinhole camera
(orbit, dolly, pan or static) with a random field of view. Rendering is exact ray casting
against the analytic primitives, vectorized over all rays of all views. Colours are solid
(3-D) procedural textures evaluated on the hit point in the surface's own frame, so a surface
point keeps exactly its colour in every view (unlit, on purpose: colour constancy makes the
matching signal clean and the "same colour in source and target" check exact up to
interpolation).

Scene units are metres; the room frame has y pointing down like the OpenCV camera. All
outputs are expressed in the view-0 camera frame (world = view 0, extrinsics world-to-camera).
Frame ``i`` is scene time ``i``: objects move by ``velocity * i + accel * i**2 / 2`` and turn
by ``spin * i`` about a fixed axis (smooth rigid motion).

Query sampling choices (exposed as knobs; docs/architecture.md): ``dynamic_query_fraction`` of the
queries of each pair sit on pixels of moving objects in the source view (default 0.5, while
moving pixels cover only ~5-20 % of an image) and ``self_pair_fraction`` of the ``T`` ordered
``(s, t)`` pairs are self-pairs (default 0.25, at least one). Queries sit at pixel centres
(integer grid) unless ``subpixel=True``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch import Tensor
from torch.utils.data import Dataset

from uq4r.data.sample import DYNAMIC_THRESHOLD_M, normalize_sample
from uq4r.geometry import invert_extrinsics, normalized_to_pixel, pixel_to_normalized, project, transform_points
from uq4r.registry import DATASETS

__all__ = [
    "CAMERA_MOTIONS",
    "PRIMITIVES",
    "check_camera_mix",
    "SyntheticClip",
    "SyntheticScene",
    "SyntheticDataset",
    "sample_pairs",
    "split_counts",
]

CAMERA_MOTIONS = ("orbit", "dolly", "pan", "static")
PRIMITIVES = ("ellipsoid", "box", "cylinder")
_EPS_T = 1e-4
_BIG = 1e10
_NUM_ROOM_FACES = 6


@dataclass
class SyntheticClip:
    """Rendered views: images (T,3,H,W), depth (T,H,W), depth_valid, object_id (T,H,W) long
    (0 = static background, k = object k), intrinsics (T,3,3), extrinsics (T,4,4) world(=view 0)-to-camera."""

    images: Tensor
    depth: Tensor
    depth_valid: Tensor
    object_id: Tensor
    intrinsics: Tensor
    extrinsics: Tensor


def split_counts(total: int, parts: int) -> Tensor:
    """Split ``total`` items as evenly as possible over ``parts``: (parts,) long, first ones get the extra."""
    if parts < 1:
        raise ValueError(f"parts must be >= 1, got {parts}")
    base = torch.full((parts,), total // parts, dtype=torch.long)
    base[: total % parts] += 1
    return base


def sample_pairs(
    num_views: int, self_pair_fraction: float, generator: torch.Generator, num_pairs: int | None = None
) -> Tensor:
    """``num_pairs`` (default N = num_views) ordered (s, t) pairs including >= 1 self-pair: (P, 2) long."""
    if num_views < 1:
        raise ValueError(f"num_views must be >= 1, got {num_views}")
    if not 0.0 <= self_pair_fraction <= 1.0:
        raise ValueError(f"self_pair_fraction must be in [0, 1], got {self_pair_fraction}")
    P = num_views if num_pairs is None else int(num_pairs)
    n_cross_avail = num_views * (num_views - 1)
    n_self = max(1, int(round(P * self_pair_fraction)))
    if n_cross_avail == 0:
        n_self = P
    n_cross = P - n_self
    s_self = torch.randint(0, num_views, (n_self,), generator=generator)
    pairs = [torch.stack([s_self, s_self], dim=-1)]
    if n_cross > 0:
        # Index the N(N-1) ordered pairs s != t; without replacement while they last.
        if n_cross <= n_cross_avail:
            k = torch.randperm(n_cross_avail, generator=generator)[:n_cross]
        else:
            k = torch.randint(0, n_cross_avail, (n_cross,), generator=generator)
        s = k // (num_views - 1)
        t = k % (num_views - 1)
        t = t + (t >= s).long()
        pairs.append(torch.stack([s, t], dim=-1))
    return torch.cat(pairs, dim=0)


def _look_at(center: Tensor, target: Tensor) -> Tensor:
    """Camera-to-world (N,4,4) for cameras at center (N,3) looking at target (N,3); y down, z forward."""
    z = torch.nn.functional.normalize(target - center, dim=-1)
    down = torch.tensor([0.0, 1.0, 0.0]).expand_as(z)
    x = torch.nn.functional.normalize(torch.cross(down, z, dim=-1), dim=-1)
    y = torch.cross(z, x, dim=-1)
    c2w = torch.eye(4).repeat(center.shape[0], 1, 1)
    c2w[:, :3, :3] = torch.stack([x, y, z], dim=-1)
    c2w[:, :3, 3] = center
    return c2w


def _uniform(g: torch.Generator, lo: float, hi: float, *shape: int) -> Tensor:
    return lo + (hi - lo) * torch.rand(shape if shape else (1,), generator=g)


def check_camera_mix(
    weights: Mapping[str, float] | None, speed: Mapping[str, Sequence[float]] | None
) -> tuple[dict[str, float], dict[str, tuple[float, float]]]:
    """``camera_weights`` {kind: weight >= 0}, ``camera_speed`` {kind: [lo, hi] factor > 0} -> checked copies."""
    w = {str(k): float(v) for k, v in dict(weights or {}).items()}
    raw = {str(k): [float(x) for x in v] for k, v in dict(speed or {}).items()}
    bad = sorted(set(w) - set(CAMERA_MOTIONS)) + sorted(set(raw) - set(CAMERA_MOTIONS[:3]))
    if bad:
        raise ValueError(
            f"camera_weights names one of {CAMERA_MOTIONS} and camera_speed one of {CAMERA_MOTIONS[:3]}, got {bad}"
        )
    if w and (min(w.values()) < 0 or sum(w.values()) <= 0):
        raise ValueError(f"camera_weights must be >= 0 with a positive sum, got {w}")
    for k, v in raw.items():
        if len(v) != 2 or not 0 < v[0] <= v[1]:
            raise ValueError(f"camera_speed.{k} must be [lo, hi] with 0 < lo <= hi, got {v}")
    return w, {k: (v[0], v[1]) for k, v in raw.items()}


def _camera_path(
    g: torch.Generator,
    room_half: Tensor,
    camera_motion: str,
    T: int,
    side: torch.Generator | None = None,
    weights: Mapping[str, float] | None = None,
    speed: Mapping[str, tuple[float, float]] | None = None,
) -> tuple[str, Tensor, Tensor]:
    """Camera motion of a scene drawn from ``g`` -> (kind, look-at point (3,), camera-to-world (T, 4, 4), room frame).

    ``camera_motion`` "random" picks one of CAMERA_MOTIONS; each motion has a random sign.
    ``weights`` (with "random") and ``speed`` (a factor range on the kind's rate or step) draw from
    ``side``, so ``g``'s stream, and every clip made without them, stays as it was.
    """
    kind = camera_motion
    if kind == "random":
        kind = CAMERA_MOTIONS[int(torch.randint(0, len(CAMERA_MOTIONS), (1,), generator=g))]
        if weights:
            assert side is not None
            p = torch.tensor([float(weights.get(k, 0.0)) for k in CAMERA_MOTIONS])
            kind = CAMERA_MOTIONS[int(torch.multinomial(p, 1, generator=side))]
    factor = 1.0
    if speed and kind in speed:
        assert side is not None
        factor = float(_uniform(side, *speed[kind]))
    look = torch.cat([_uniform(g, -0.3, 0.3), _uniform(g, -0.2, 0.5), _uniform(g, -0.3, 0.3)])
    r_max = float(room_half[[0, 2]].min()) - 0.6
    radius = float(_uniform(g, 2.4, max(2.5, r_max)))
    az0 = float(_uniform(g, -math.pi, math.pi))
    cam_y = float(_uniform(g, -0.6, 0.2))
    i = torch.arange(T, dtype=torch.float32)
    steps = max(T - 1, 1)

    def on_circle(az: Tensor, r: float) -> Tensor:
        return torch.stack([look[0] + r * torch.sin(az), torch.full_like(az, cam_y), look[2] - r * torch.cos(az)], -1)

    sign = 1.0 if float(torch.rand(1, generator=g)) < 0.5 else -1.0
    if kind == "orbit":
        rate = factor * sign * math.radians(float(_uniform(g, 1.5, 4.0))) * min(1.0, 24.0 / steps)
        centers = on_circle(az0 + rate * i, radius)
        c2w = _look_at(centers, look.expand(T, 3))
    elif kind == "dolly":
        c0 = on_circle(torch.tensor([az0]), radius)
        fwd = torch.nn.functional.normalize(look - c0[0], dim=0)
        step = factor * sign * float(_uniform(g, 0.04, 0.1)) * min(1.0, 16.0 / steps)
        centers = c0 + (i - (T - 1) / 2)[:, None] * step * fwd
        c2w = _look_at(centers, centers + fwd)
    elif kind == "pan":
        c0 = on_circle(torch.tensor([az0]), radius).expand(T, 3)
        rate = factor * sign * math.radians(float(_uniform(g, 1.0, 3.0))) * min(1.0, 16.0 / steps)
        yaw = (i - (T - 1) / 2) * rate
        base = look - c0[0]
        dirs = torch.stack(
            [
                base[0] * torch.cos(yaw) - base[2] * torch.sin(yaw),
                base[1].expand(T),
                base[0] * torch.sin(yaw) + base[2] * torch.cos(yaw),
            ],
            -1,
        )
        c2w = _look_at(c0, c0 + dirs)
    else:
        c0 = on_circle(torch.tensor([az0]), radius).expand(T, 3)
        c2w = _look_at(c0, look.expand(T, 3))
    return kind, look, c2w


class SyntheticScene:
    """One procedurally sampled dynamic scene; deterministic for ``seed``.

    Build it, then ``render()`` the views, ``query(uv, s, t)`` exact ground truth for any
    queries, ``sample(...)`` a sample-contract dict, or ``tracks(n)`` dense trajectories.
    """

    def __init__(
        self,
        seed: int,
        num_views: int = 8,
        height: int = 128,
        width: int = 128,
        num_objects: int | Sequence[int] = (1, 4),
        camera_motion: str = "random",
        fov_deg: Sequence[float] = (45.0, 75.0),
        object_speed: Sequence[float] = (0.04, 0.12),
        primitives: Sequence[str] = PRIMITIVES,
        camera_weights: Mapping[str, float] | None = None,
        camera_speed: Mapping[str, Sequence[float]] | None = None,
    ) -> None:
        if num_views < 1 or height < 1 or width < 1:
            raise ValueError(f"need num_views, height, width >= 1, got {num_views}, {height}, {width}")
        if camera_motion not in CAMERA_MOTIONS + ("random",):
            raise ValueError(f"camera_motion must be one of {CAMERA_MOTIONS + ('random',)}, got '{camera_motion}'")
        bad = [p for p in primitives if p not in PRIMITIVES]
        if bad or not primitives:
            raise ValueError(f"primitives must be a non-empty subset of {PRIMITIVES}, got {list(primitives)}")
        self.seed, self.T, self.H, self.W = int(seed), int(num_views), int(height), int(width)
        g = torch.Generator().manual_seed(self.seed)
        self.generator = g
        T = self.T
        # ---- room, camera -------------------------------------------------------------
        self.room_half = torch.cat([_uniform(g, 3.0, 5.0), _uniform(g, 1.6, 2.5), _uniform(g, 3.0, 5.0)])
        mix, rates = check_camera_mix(camera_weights, camera_speed)
        if mix and camera_motion != "random":
            raise ValueError(f"camera_weights mix the motions of camera_motion 'random', not of '{camera_motion}'")
        side = torch.Generator().manual_seed(1_000_003 * self.seed + 11) if mix or rates else None
        kind, look, c2w = _camera_path(g, self.room_half, camera_motion, T, side, mix, rates)
        self.camera_motion = kind
        i = torch.arange(T, dtype=torch.float32)
        steps = max(T - 1, 1)
        self.cam_c2w = c2w  # (T,4,4), room frame
        fov_h = math.radians(float(_uniform(g, float(fov_deg[0]), float(fov_deg[1]))))
        f = (self.W / 2.0) / math.tan(fov_h / 2.0)
        K = torch.tensor([[f, 0.0, (self.W - 1) / 2.0], [0.0, f, (self.H - 1) / 2.0], [0.0, 0.0, 1.0]])
        self.K = K.expand(T, 3, 3).clone()
        # ---- objects ------------------------------------------------------------------
        if isinstance(num_objects, int):
            n_obj = num_objects
        else:
            lo, hi = int(num_objects[0]), int(num_objects[1])
            n_obj = int(torch.randint(lo, hi + 1, (1,), generator=g))
        if n_obj < 0:
            raise ValueError(f"num_objects must be >= 0, got {num_objects}")
        self.num_objects = n_obj
        prim_idx = torch.randint(0, len(primitives), (n_obj,), generator=g)
        self.obj_kind = [primitives[int(k)] for k in prim_idx]
        half = _uniform(g, 0.18, 0.45, n_obj, 3)
        for k, p in enumerate(self.obj_kind):
            if p == "ellipsoid" and float(torch.rand(1, generator=g)) < 0.5:
                half[k] = half[k, 0]  # a sphere
            if p == "cylinder":
                half[k, 1] = half[k, 0]
        self.obj_half = half
        cam0 = c2w[0, :3, 3]
        c0 = look + _uniform(g, -1.0, 1.0, n_obj, 3) * torch.tensor([1.1, 0.5, 1.1])
        # Keep objects clear of the first camera so it never starts inside one.
        away = c0 - cam0
        dist = away.norm(dim=-1, keepdim=True)
        min_d = half.max(dim=-1, keepdim=True).values + 0.8
        c0 = torch.where(dist < min_d, cam0 + away / dist.clamp_min(1e-6) * min_d, c0)
        speed = _uniform(g, float(object_speed[0]), float(object_speed[1]), n_obj) * min(1.0, 16.0 / steps)
        vel = torch.nn.functional.normalize(torch.randn(n_obj, 3, generator=g), dim=-1) * speed[:, None]
        vel[:, 1] *= 0.4
        acc = torch.randn(n_obj, 3, generator=g) * 0.004 * min(1.0, 16.0 / steps) ** 2
        axis = torch.nn.functional.normalize(torch.randn(n_obj, 3, generator=g), dim=-1)
        spin = torch.deg2rad(_uniform(g, 1.0, 6.0, n_obj)) * min(1.0, 16.0 / steps)
        R0 = axis_angle_to_rotation_matrix(torch.randn(n_obj, 3, generator=g))
        rot_t = axis_angle_to_rotation_matrix((axis[None] * spin[None, :, None] * i[:, None, None]).reshape(-1, 3))
        self.obj_R = (rot_t.reshape(T, n_obj, 3, 3) @ R0[None]) if n_obj else torch.zeros(T, 0, 3, 3)
        self.obj_c = c0[None] + vel[None] * i[:, None, None] + 0.5 * acc[None] * i[:, None, None] ** 2
        # ---- textures: one parameter set per surface (6 room faces, then objects) -----------
        S = _NUM_ROOM_FACES + n_obj
        w = -torch.log(torch.rand(S, 3, generator=g).clamp_min(1e-6))
        self.tex_params = torch.cat(
            [
                torch.rand(S, 3, generator=g) * 100.0,  # noise offset
                torch.rand(S, 3, generator=g) * 0.8 + 0.1,  # colour a
                torch.rand(S, 3, generator=g) * 0.8 + 0.1,  # colour b
                torch.nn.functional.normalize(torch.randn(S, 3, generator=g), dim=-1),  # stripe direction
                _uniform(g, 1.5, 6.0, S, 1),  # noise frequency (1/m)
                _uniform(g, 6.0, 30.0, S, 1),  # stripe angular frequency (rad/m)
                _uniform(g, 0.12, 0.5, S, 1),  # checker cell (m)
                w / w.sum(-1, keepdim=True),  # noise / stripes / checker mix
            ],
            dim=1,
        )
        self.noise_table = _noise_lattice(g)
        self._clip: SyntheticClip | None = None
        self.world_from_room = invert_extrinsics(c2w[:1])[0]  # room -> view-0 camera frame

    # ---- ray casting ---------------------------------------------------------------------
    def cast(self, origins: Tensor, dirs: Tensor, time: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Nearest hit of rays (B,N,3),(B,N,3) in the room frame; batch b is seen at frame time[b] (B,).

        Origins may be (B,1,3) (one camera centre per batch, much cheaper). Returns ray parameter lam (B,N) (hit = o + lam d, d not normalized), surface id (B,N) long
        (0..5 room faces, 6 + k object k) and the hit in that surface's own frame (B,N,3) metres.
        """
        if (
            dirs.ndim != 3
            or dirs.shape[-1] != 3
            or origins.ndim != 3
            or origins.shape[0] != dirs.shape[0]
            or origins.shape[1] not in (1, dirs.shape[1])
            or origins.shape[-1] != 3
        ):
            raise ValueError(
                f"need dirs (B,N,3) and origins (B,N,3) or (B,1,3), got {tuple(origins.shape)}, {tuple(dirs.shape)}"
            )
        if time.shape != origins.shape[:1]:
            raise ValueError(f"time must be (B,), got {tuple(time.shape)} for rays {tuple(origins.shape)}")
        lo, hi = -self.room_half, self.room_half
        inv = 1.0 / torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
        t_wall = torch.maximum((lo - origins) * inv, (hi - origins) * inv)  # exit distance per axis
        lam, axis = t_wall.min(dim=-1)
        positive = torch.gather(dirs, -1, axis[..., None])[..., 0] > 0
        sid = axis * 2 + positive.long()
        local = origins + lam[..., None] * dirs
        for k, kind in enumerate(self.obj_kind):
            R = self.obj_R[time, k]  # (B,3,3) object-to-room
            c = self.obj_c[time, k][:, None]
            a = self.obj_half[k]
            o = ((origins - c) @ R) / a  # row vectors: (R^T x)^T = x^T R
            d = (dirs @ R) / a
            lam_k = _intersect_unit(kind, o, d)
            closer = lam_k < lam
            lam = torch.where(closer, lam_k, lam)
            sid = torch.where(closer, torch.full_like(sid, _NUM_ROOM_FACES + k), sid)
            local = torch.where(closer[..., None], (o + lam_k[..., None] * d) * a, local)
        return lam, sid, local

    def _texture(self, p: Tensor, sid: Tensor) -> Tensor:
        """Solid texture colours (N,3) in [0,1] at surface-frame points p (N,3) of surfaces sid (N,)."""
        prm = self.tex_params[sid]  # one gather of all per-surface parameters
        off, col_a, col_b, sdir = prm[:, 0:3], prm[:, 3:6], prm[:, 6:9], prm[:, 9:12]
        freq, sfreq, cell, w = prm[:, 12:13], prm[:, 13:14], prm[:, 14:15], prm[:, 15:18]
        q = (p + off) * freq
        n = _value_noise(torch.stack([q, q * 3.1]), self.noise_table)  # (2,N) two octaves
        n1 = 0.65 * n[0] + 0.35 * n[1]
        phase = (p * sdir).sum(-1) * sfreq[:, 0] + 4.0 * n1
        stripes = 0.5 + 0.5 * torch.sin(phase)
        checker = torch.floor(p / cell).sum(-1).remainder(2)
        m = (w[:, 0] * n1 + w[:, 1] * stripes + w[:, 2] * checker)[:, None]
        shade = 0.7 + 0.6 * (n[1, :, None] - 0.5)  # fine-scale brightness grain to match on
        return (torch.lerp(col_a, col_b, m) * shade).clamp(0.0, 1.0)

    def _camera_rays(self, uv: Tensor, view: Tensor) -> tuple[Tensor, Tensor]:
        """Room-frame origins (B,1,3) and directions (B,N,3) of uv (B,N,2) in views (B,); camera z of d is 1."""
        xy = normalized_to_pixel(uv, self.H, self.W)
        K = self.K[view]
        d_cam = torch.cat([(xy - K[:, None, :2, 2]) / K[:, None, [0, 1], [0, 1]], torch.ones_like(xy[..., :1])], -1)
        c2w = self.cam_c2w[view]
        return c2w[:, None, :3, 3], d_cam @ c2w[:, :3, :3].transpose(-1, -2)

    # ---- outputs -------------------------------------------------------------------------
    def render(self) -> SyntheticClip:
        """Render all views (cached): see SyntheticClip."""
        if self._clip is not None:
            return self._clip
        T, H, W = self.T, self.H, self.W
        uv = pixel_to_normalized(
            torch.stack(
                torch.meshgrid(
                    torch.arange(W, dtype=torch.float32), torch.arange(H, dtype=torch.float32), indexing="xy"
                ),
                -1,
            ).reshape(-1, 2),
            H,
            W,
        )
        view = torch.arange(T)
        o, d = self._camera_rays(uv.expand(T, H * W, 2), view)
        lam, sid, local = self.cast(o, d, view)
        lam, sid, local = lam.reshape(-1), sid.reshape(-1), local.reshape(-1, 3)
        rgb = self._texture(local, sid)
        obj = (sid - _NUM_ROOM_FACES + 1).clamp_min(0)
        w2c = invert_extrinsics(self.cam_c2w) @ self.cam_c2w[0]  # view-0 frame -> camera
        self._clip = SyntheticClip(
            images=rgb.reshape(T, H, W, 3).permute(0, 3, 1, 2).contiguous(),
            depth=lam.reshape(T, H, W).contiguous(),  # d has camera z = 1, so lam is z-depth
            depth_valid=torch.ones(T, H, W, dtype=torch.bool),
            object_id=obj.reshape(T, H, W),
            intrinsics=self.K.clone(),
            extrinsics=w2c,
        )
        return self._clip

    def query(self, uv: Tensor, s: Tensor, t: Tensor) -> dict[str, Tensor]:
        """Exact metric ground truth for queries uv (Q,2), s (Q,), t (Q,): sample-contract query fields."""
        if uv.ndim != 2 or uv.shape[-1] != 2 or s.shape != uv.shape[:1] or t.shape != uv.shape[:1]:
            raise ValueError(
                f"need uv (Q,2), s (Q,), t (Q,); got {tuple(uv.shape)}, {tuple(s.shape)}, {tuple(t.shape)}"
            )
        if uv.shape[0] and (min(int(s.min()), int(t.min())) < 0 or max(int(s.max()), int(t.max())) >= self.T):
            raise ValueError(f"query views must be in 0..{self.T - 1}")
        s, t = s.long(), t.long()
        o, d = self._camera_rays(uv[:, None], s)
        lam, sid, local = (x[:, 0] for x in self.cast(o, d, s))
        o, d = o[:, 0], d[:, 0]
        X_s = o + lam[:, None] * d
        X_t = X_s.clone()
        is_obj = sid >= _NUM_ROOM_FACES
        if is_obj.any():
            k = sid[is_obj] - _NUM_ROOM_FACES
            X_t[is_obj] = torch.einsum("nij,nj->ni", self.obj_R[t[is_obj], k], local[is_obj]) + self.obj_c[t[is_obj], k]
        same = s == t
        X_t = torch.where(same[:, None], X_s, X_t)
        # Visibility: nothing on the segment from camera t to the target point.
        c_t = self.cam_c2w[t, :3, 3]
        lam_t = self.cast(c_t[:, None], (X_t - c_t)[:, None], t)[0][:, 0]
        w2c = invert_extrinsics(self.cam_c2w[t])
        Y = torch.einsum("nij,nj->ni", w2c[:, :3, :3], X_t) + w2c[:, :3, 3]
        tuv, z = project(Y[:, None], self.K[t], self.H, self.W)
        tuv, z = tuv[:, 0], z[:, 0]
        tuv = torch.where(same[:, None], uv, tuv)
        inside = (tuv.abs() <= 1).all(-1) & (z > 1e-6)
        visible = same | (inside & (lam_t >= 1 - 1e-4))
        to_world = self.world_from_room
        P = transform_points(to_world, X_t)
        flow = (X_t - X_s) @ to_world[:3, :3].T
        flow = torch.where(same[:, None], torch.zeros_like(flow), flow)
        valid = (uv.abs() <= 1).all(-1)
        return {
            "target_uv": tuv * valid[:, None],
            "target_point": P * valid[:, None],
            "flow": flow * valid[:, None],
            "target_visible": visible & valid,
            "query_valid": valid,
            "dynamic": (flow.norm(dim=-1) > DYNAMIC_THRESHOLD_M) & valid,
        }

    def sample_queries(
        self,
        num_queries: int,
        pairs: Tensor,
        dynamic_query_fraction: float = 0.5,
        subpixel: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Queries split evenly over pairs (P,2): uv (Q,2), s (Q,), t (Q,); a share on moving pixels of view s."""
        if pairs.ndim != 2 or pairs.shape[-1] != 2:
            raise ValueError(f"pairs must be (P,2), got {tuple(pairs.shape)}")
        if not 0.0 <= dynamic_query_fraction <= 1.0:
            raise ValueError(f"dynamic_query_fraction must be in [0, 1], got {dynamic_query_fraction}")
        g = generator or self.generator
        clip = self.render()
        P, HW = pairs.shape[0], self.H * self.W
        counts = split_counts(num_queries, P)
        n_max = int(counts.max()) if P else 0
        if n_max == 0:
            z = torch.zeros(0, dtype=torch.long)
            return torch.zeros(0, 2), z, z
        moving = (clip.object_id[pairs[:, 0]].reshape(P, HW) > 0).float()
        n_mov = moving.sum(-1, keepdim=True)
        frac = torch.where(n_mov > 0, torch.full_like(n_mov, dynamic_query_fraction), torch.zeros_like(n_mov))
        frac = torch.where(n_mov == HW, torch.ones_like(n_mov), frac)
        weights = moving * frac / n_mov.clamp_min(1) + (1 - moving) * (1 - frac) / (HW - n_mov).clamp_min(1)
        pix = torch.multinomial(weights, n_max, replacement=True, generator=g)  # (P, n_max)
        keep = torch.arange(n_max)[None] < counts[:, None]
        pix = pix[keep]
        s = pairs[:, 0, None].expand(P, n_max)[keep]
        t = pairs[:, 1, None].expand(P, n_max)[keep]
        xy = torch.stack([pix % self.W, pix // self.W], -1).float()
        if subpixel:
            xy = xy + torch.rand(xy.shape, generator=g) - 0.5
        return pixel_to_normalized(xy, self.H, self.W), s, t

    def sample(
        self,
        num_queries: int = 2048,
        dynamic_query_fraction: float = 0.5,
        self_pair_fraction: float = 0.25,
        subpixel: bool = False,
        normalize: bool = True,
        name: str = "synthetic",
    ) -> dict[str, Any]:
        """A sample-contract dict for this scene (normalized by the clip scale unless normalize=False)."""
        clip = self.render()
        pairs = sample_pairs(self.T, self_pair_fraction, self.generator)
        uv, s, t = self.sample_queries(num_queries, pairs, dynamic_query_fraction, subpixel)
        gt = self.query(uv, s, t)
        out: dict[str, Any] = {
            "images": clip.images,
            "depth": clip.depth,
            "depth_valid": clip.depth_valid,
            "intrinsics": clip.intrinsics,
            "extrinsics": clip.extrinsics,
            "query_uv": uv,
            "query_s": s,
            "query_t": t,
            **gt,
            "scale": torch.tensor(1.0),
            "dataset": name,
        }
        return normalize_sample(out) if normalize else out

    def tracks(self, num_tracks: int, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Dense trajectories of ``num_tracks`` surface points picked on random source views.

        Returns trajs_3d (T,N,3) view-0 frame metres, trajs_2d (T,N,2) pixel coords, visibs (T,N),
        valids (T,N) bool, object_id (N,) long (0 = static).
        """
        g = generator or self.generator
        T, H, W, N = self.T, self.H, self.W, int(num_tracks)
        src = torch.randint(0, T, (N,), generator=g)
        xy = torch.stack([torch.randint(0, W, (N,), generator=g), torch.randint(0, H, (N,), generator=g)], -1).float()
        uv = pixel_to_normalized(xy, H, W)
        gt = self.query(uv.repeat(T, 1), src.repeat(T), torch.arange(T).repeat_interleave(N))
        o, d = self._camera_rays(uv[:, None], src)
        sid = self.cast(o, d, src)[1][:, 0]
        return {
            "trajs_3d": gt["target_point"].reshape(T, N, 3),
            "trajs_2d": normalized_to_pixel(gt["target_uv"], H, W).reshape(T, N, 2),
            "visibs": gt["target_visible"].reshape(T, N),
            "valids": gt["query_valid"].reshape(T, N),
            "object_id": (sid - _NUM_ROOM_FACES + 1).clamp_min(0),
        }


def _intersect_unit(kind: str, o: Tensor, d: Tensor) -> Tensor:
    """Front-face hit parameter (...,) of rays (...,3) with the unit primitive; _BIG where missed."""
    big = torch.full_like(o[..., 0], _BIG)
    if kind == "ellipsoid":
        a = (d * d).sum(-1)
        b = (o * d).sum(-1)
        c = (o * o).sum(-1) - 1.0
        disc = b * b - a * c
        lam = (-b - disc.clamp_min(0).sqrt()) / a.clamp_min(1e-20)
        return torch.where((disc >= 0) & (lam > _EPS_T), lam, big)
    if kind == "box":
        safe = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
        t1, t2 = (-1 - o) / safe, (1 - o) / safe
        tmin = torch.minimum(t1, t2).max(-1).values
        tmax = torch.maximum(t1, t2).min(-1).values
        return torch.where((tmax >= tmin) & (tmin > _EPS_T), tmin, big)
    if kind == "cylinder":  # axis z, radius 1, |z| <= 1
        a = d[..., 0] ** 2 + d[..., 1] ** 2
        b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
        c = o[..., 0] ** 2 + o[..., 1] ** 2 - 1.0
        disc = b * b - a * c
        side = (-b - disc.clamp_min(0).sqrt()) / a.clamp_min(1e-20)
        z_side = o[..., 2] + side * d[..., 2]
        side_ok = (disc >= 0) & (a > 1e-20) & (side > _EPS_T) & (z_side.abs() <= 1)
        dz = torch.where(d[..., 2].abs() < 1e-12, torch.full_like(d[..., 2], 1e-12), d[..., 2])
        cap = torch.minimum((-1 - o[..., 2]) / dz, (1 - o[..., 2]) / dz)  # entering cap
        xy = o[..., :2] + cap[..., None] * d[..., :2]
        cap_ok = (cap > _EPS_T) & ((xy * xy).sum(-1) <= 1)
        return torch.minimum(torch.where(side_ok, side, big), torch.where(cap_ok, cap, big))
    raise ValueError(f"unknown primitive '{kind}', expected one of {PRIMITIVES}")


_NOISE_PERIOD = 64


def _noise_lattice(generator: torch.Generator) -> Tensor:
    """Random lattice values (1,1,P+1,P+1,P+1), periodic (last slice repeats the first)."""
    v = torch.rand(_NOISE_PERIOD, _NOISE_PERIOD, _NOISE_PERIOD, generator=generator)
    v = torch.cat([v, v[:1]], 0)
    v = torch.cat([v, v[:, :1]], 1)
    v = torch.cat([v, v[:, :, :1]], 2)
    return v[None, None].contiguous()


def _value_noise(p: Tensor, lattice: Tensor) -> Tensor:
    """Smooth periodic 3-D value noise in [0,1] at points p (..., 3).

    The smoothstep fade is folded into the coordinates so that one trilinear ``grid_sample``
    does the lattice interpolation (much faster on CPU than gathering 8 hashed corners).
    """
    pf = torch.floor(p)
    f = p - pf
    q = torch.remainder(pf, _NOISE_PERIOD) + f * f * (3 - 2 * f)
    grid = (q / _NOISE_PERIOD * 2 - 1).reshape(1, 1, 1, -1, 3)
    out = torch.nn.functional.grid_sample(lattice, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(p.shape[:-1])


@DATASETS.register(
    "synthetic",
    test_config={"num_clips": 2, "num_views": 3, "height": 28, "width": 28, "num_queries": 64},
)
class SyntheticDataset(Dataset):
    """Map-style dataset of procedural dynamic clips; clip i is rendered from ``seed + i``.

    Returns sample-contract dicts (normalized by the clip scale unless ``normalize=False``;
    ``augment`` = True or ClipAugment kwargs adds photometric/blur/JPEG augmentation).
    ``num_views`` may be an int or a (min, max) range drawn per clip. ``object_speed``
    (metres per frame, (min, max)) sets how far objects move -- larger motion makes scene
    flow easier to learn for small models. ``camera_weights`` ({kind: weight}, with
    ``camera_motion: random``) sets the mix of camera motions (uniform when unset) and
    ``camera_speed`` ({orbit|dolly|pan: [lo, hi]}) scales a kind's rate or step by a factor drawn
    per clip; clips made without them are unchanged.
    """

    def __init__(
        self,
        num_clips: int = 1000,
        num_views: int | Sequence[int] = 8,
        height: int = 128,
        width: int = 128,
        num_queries: int = 2048,
        num_objects: int | Sequence[int] = (1, 4),
        camera_motion: str = "random",
        fov_deg: Sequence[float] = (45.0, 75.0),
        object_speed: Sequence[float] = (0.04, 0.12),
        camera_weights: Mapping[str, float] | None = None,
        camera_speed: Mapping[str, Sequence[float]] | None = None,
        dynamic_query_fraction: float = 0.5,
        self_pair_fraction: float = 0.25,
        subpixel: bool = False,
        normalize: bool = True,
        augment: dict[str, Any] | bool | None = None,
        seed: int = 0,
    ) -> None:
        if num_clips < 1:
            raise ValueError(f"num_clips must be >= 1, got {num_clips}")
        if not 0.0 <= dynamic_query_fraction <= 1.0:
            raise ValueError(f"dynamic_query_fraction must be in [0, 1], got {dynamic_query_fraction}")
        if not 0.0 <= self_pair_fraction <= 1.0:
            raise ValueError(f"self_pair_fraction must be in [0, 1], got {self_pair_fraction}")
        self.num_clips, self.num_views = int(num_clips), num_views
        self.height, self.width, self.num_queries = int(height), int(width), int(num_queries)
        self.num_objects, self.camera_motion, self.fov_deg = num_objects, camera_motion, tuple(fov_deg)
        self.object_speed = tuple(object_speed)
        self.camera_weights, self.camera_speed = check_camera_mix(camera_weights, camera_speed)
        self.dynamic_query_fraction, self.self_pair_fraction = float(dynamic_query_fraction), float(self_pair_fraction)
        self.subpixel, self.normalize, self.seed = bool(subpixel), bool(normalize), int(seed)
        SyntheticScene(
            self.seed,
            1,
            2,
            2,
            num_objects,
            camera_motion,
            fov_deg,
            self.object_speed,
            camera_weights=self.camera_weights,
            camera_speed=self.camera_speed,
        )  # fail early on bad options
        self.augment = None
        if augment:
            from uq4r.data.augment import ClipAugment

            self.augment = ClipAugment(**(augment if isinstance(augment, dict) else {}))

    def __len__(self) -> int:
        return self.num_clips

    def scene(self, index: int) -> SyntheticScene:
        """The scene of clip ``index`` (rendered from seed + index)."""
        if not 0 <= index < self.num_clips:
            raise IndexError(f"clip index {index} out of range for {self.num_clips} clips")
        T = self.num_views
        if not isinstance(T, int):
            g = torch.Generator().manual_seed(10_000_019 * (self.seed + index) + 7)
            T = int(torch.randint(int(T[0]), int(T[1]) + 1, (1,), generator=g))
        return SyntheticScene(
            self.seed + index,
            T,
            self.height,
            self.width,
            self.num_objects,
            self.camera_motion,
            self.fov_deg,
            self.object_speed,
            camera_weights=self.camera_weights,
            camera_speed=self.camera_speed,
        )

    def __getitem__(self, index: int) -> dict[str, Any]:
        """Sample-contract dict of clip ``index`` (photometrically augmented if ``augment``)."""
        s = self.scene(int(index)).sample(
            self.num_queries, self.dynamic_query_fraction, self.self_pair_fraction, self.subpixel, self.normalize
        )
        if self.augment is not None:
            s["images"] = self.augment(s["images"], seed=self.seed + int(index))
        return s
