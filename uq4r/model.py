"""UniQuery4R: encode a clip once, answer any number of (u, v, s, t) queries from it.

Data flow (shapes for B clips of T views, H x W pixels, Q queries, decoder width D)::

    images (B,T,3,H,W) --backbone--> 4 x tokens (B,T,h,w,C_l) + camera tokens (B,T,C)
        --pyramid (Linear+PixelShuffle)--> 4 x (B,D,T,h*s_l,w*s_l)        } EncodedClip
        --camera head--> per-view 9-D cameras, one per refinement step     }
    query (uv (B,Q,2), s, t (B,Q)):
        bilinear samples of view s at uv on every level --fusion--> q_s (B,Q,D)
        q_s (+ uv embedding) cross-attends to the flattened deepest map of view t --> q_c
        heads: point / flow / corr / confidences from q_c, depth from q_s
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from uq4r import geometry
from uq4r.backbones.base import BackboneOutput
from uq4r.contracts import QUERY_FIELDS, RAW_KEY_ALIASES, HeadInput, canonical_raw_key
from uq4r.decoders.position import token_centres
from uq4r.decoders.sampling import sample_views
from uq4r.heads.camera import encoding_to_matrices, rebase_to_first_view
from uq4r.registry import BACKBONES, DECODERS, FUSIONS, HEADS, MATCHERS, POSITIONS, PYRAMIDS, REFINERS, to_plain
from uq4r.runtime.inputs import param_dtype, prepare_images

if TYPE_CHECKING:
    from omegaconf import DictConfig

__all__ = ["EncodedClip", "QueryOutput", "RawOutputs", "UniQuery4R", "QUERY_FIELDS", "HeadInput"]


class RawOutputs(dict):
    """``QueryOutput.raw``: a dict whose former key names (contracts.RAW_KEY_ALIASES) still read, with a DeprecationWarning."""

    def __init__(self, items: Mapping[str, Tensor] | None = None) -> None:
        super().__init__()
        for k, v in (items or {}).items():
            self[canonical_raw_key(k)] = v  # a plugin head that still writes an old name lands under the new one

    def __missing__(self, key: str) -> Tensor:
        new = RAW_KEY_ALIASES.get(key)
        if new is not None and dict.__contains__(self, new):
            return dict.__getitem__(self, canonical_raw_key(key))
        raise KeyError(key)

    def __contains__(self, key: object) -> bool:
        return dict.__contains__(self, key) or (
            key in RAW_KEY_ALIASES and dict.__contains__(self, RAW_KEY_ALIASES[key])
        )

    def get(self, key: str, default: Any = None) -> Any:
        """dict.get that also reads former key names."""
        return self[key] if key in self else default


@dataclass
class EncodedClip:
    """One encoding of a clip, reusable for any number of ``query`` calls.

    pyramid: 4 x (B, D, T, H_l, W_l) source feature levels, finest first.
    targets: (B, T, N, D) flattened target level (default the deepest) with position embedding (keys/values of M_t).
    cameras: per refinement step (B, T, 9) camera encodings ``[t, q_xyzw, fov_v, fov_h]``
        of world(=view 0)-to-camera extrinsics (view 0 exactly ``t = 0, q = (0, 0, 0, 1)``);
        empty when the model has no camera head.
    camera_tokens: (B, T, C) backbone camera tokens.
    image_size: (H, W) of the encoded images.
    dense: per-pixel outputs of the dense heads (``model.dense_heads``), e.g. "depth" (B, T, H_l, W_l).
    match: the matcher's embedding of every target pixel (``model.matcher``; empty without one).
    """

    pyramid: list[Tensor]
    targets: Tensor
    cameras: list[Tensor]
    camera_tokens: Tensor
    image_size: tuple[int, int]
    dense: dict[str, Tensor] = field(default_factory=dict)
    match: dict[str, Tensor] = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        """B."""
        return self.targets.shape[0]

    @property
    def num_views(self) -> int:
        """T."""
        return self.targets.shape[1]

    def camera_matrices(self, step: int = -1) -> tuple[Tensor, Tensor]:
        """(world-to-camera extrinsics (B, T, 4, 4), intrinsics (B, T, 3, 3)) from refinement ``step``.

        View 0's extrinsic is the identity (``encode`` rebases the cameras); the FoV is clamped
        into [1, 170] degrees before it becomes a focal length (``uq4r.heads.camera``): K is finite.
        """
        if not self.cameras:
            raise ValueError("this model has no camera head; no cameras were predicted")
        H, W = self.image_size
        return encoding_to_matrices(self.cameras[step], H, W)


@dataclass
class QueryOutput:
    """Per-query predictions (view-0 frame, normalized scene scale).

    point (B,Q,3) target-time 3D point; flow (B,Q,3) scene flow P(t) - P(s);
    corr (B,Q,2) absolute normalized target uv (not clipped); point_conf (B,Q) = 1 + exp(logit);
    corr_conf (B,Q,4) logits [visibility, within-one-pixel, 2 precision logits];
    depth (B,Q) source depth (z in view s); depth_conf (B,Q) = 1 + exp(logit).
    raw: every other head output (pre-activation values, flow direction/magnitude, plugin heads).
    A field is None when the model has no head for it.
    """

    point: Tensor | None = None
    flow: Tensor | None = None
    corr: Tensor | None = None
    point_conf: Tensor | None = None
    corr_conf: Tensor | None = None
    depth: Tensor | None = None
    depth_conf: Tensor | None = None
    raw: dict[str, Tensor] = field(default_factory=RawOutputs)

    def __post_init__(self) -> None:
        if not isinstance(self.raw, RawOutputs):
            self.raw = RawOutputs(self.raw)

    def require(self, name: str) -> Tensor:
        """The standard field ``name``; ValueError when the model has no head for it (it is None)."""
        v = getattr(self, name)
        if v is None:
            raise ValueError(f"the model gives no '{name}' output: no head for it is configured")
        return v

    def items(self) -> list[tuple[str, Tensor]]:
        """All non-None tensors, standard fields then raw, as (name, tensor)."""
        out = [(f, getattr(self, f)) for f in QUERY_FIELDS if getattr(self, f) is not None]
        return out + list(self.raw.items())

    def map(self, fn: Callable[[Tensor], Tensor]) -> QueryOutput:
        """Apply ``fn`` to every tensor."""
        kw = {f: (fn(getattr(self, f)) if getattr(self, f) is not None else None) for f in QUERY_FIELDS}
        return QueryOutput(**kw, raw={k: fn(v) for k, v in self.raw.items()})

    @classmethod
    def from_dict(cls, d: Mapping[str, Tensor]) -> QueryOutput:
        """Split a flat dict of head outputs into the standard fields and ``raw``."""
        std = {k: v for k, v in d.items() if k in QUERY_FIELDS}
        return cls(**std, raw={k: v for k, v in d.items() if k not in QUERY_FIELDS})

    @classmethod
    def cat(cls, outs: list[QueryOutput], dim: int = 1) -> QueryOutput:
        """Concatenate chunks along the query axis; an output without one (e.g. ``match_size`` (2,)) is shared."""
        if len(outs) == 1:
            return outs[0]
        flat = [dict(o.items()) for o in outs]
        return cls.from_dict(
            {k: torch.cat([f[k] for f in flat], dim=dim) if flat[0][k].ndim > dim else flat[0][k] for k in flat[0]}
        )


def _accepts(fn: Callable, name: str) -> bool:
    """Whether ``fn`` takes a keyword ``name`` (used to fill in derived widths, never to pick behaviour)."""
    sig = inspect.signature(fn)
    return name in sig.parameters or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values())


class UniQuery4R(nn.Module):
    """Backbone + pyramid + source fusion + cross-attention decoder + query heads + camera head.

    Every part is a registered component addressed by a config node ``{name: ..., **kwargs}``;
    the model fills in the widths that follow from its neighbours (``in_dims``, ``dim``).
    Heads read ``q_c`` unless their node names another ``input`` (:class:`uq4r.contracts.HeadInput`;
    the depth head reads ``qs``). ``position`` is the uv embedding component (default
    ``{name: fourier, num_freqs: position_freqs}``); ``position_freqs`` stays accepted because
    configs and checkpoints written without ``position`` store it.
    """

    config: DictConfig  # set by create_model (the full config)

    def __init__(
        self,
        backbone: Mapping[str, Any],
        pyramid: Mapping[str, Any],
        fusion: Mapping[str, Any],
        decoder: Mapping[str, Any],
        heads: Mapping[str, Mapping[str, Any]],
        camera_head: Mapping[str, Any] | None = None,
        dim: int = 256,
        query_position: bool = True,
        target_position: bool = True,
        position_freqs: int = 8,
        chunk_size: int = 30000,
        tile_size: int | None = 2048,
        target_level: int = -1,
        refiner: Mapping[str, Any] | None = None,
        dense_heads: Mapping[str, Mapping[str, Any] | None] | None = None,
        position: Mapping[str, Any] | str | None = None,
        matcher: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.dim = dim
        self.chunk_size = int(chunk_size)
        if tile_size is not None and int(tile_size) < 1:
            raise ValueError(f"tile_size must be >= 1 or null, got {tile_size}")
        self.tile_size = None if tile_size is None else int(tile_size)
        self._build_encoder(backbone, pyramid, fusion, int(target_level))
        self._build_decoder(decoder, query_position, target_position, position, position_freqs)
        self._build_heads(heads, dense_heads)
        self._build_refiner(refiner)
        self._build_matcher(matcher)
        self._build_camera_head(camera_head)
        self.published_weights: list[Any] = []  # the WeightsReport of each `weights:` file create_model loads

    # -- construction steps ---------------------------------------------------------------
    def _build_encoder(
        self, backbone: Mapping[str, Any], pyramid: Mapping[str, Any], fusion: Mapping[str, Any], target_level: int
    ) -> None:
        """Backbone, pyramid and source fusion, with the widths that follow from the backbone's levels."""
        self.backbone = BACKBONES.build(backbone)
        layer_dims = tuple(self.backbone.layer_dims)
        levels = getattr(self.backbone, "num_levels", None)  # declared by backbones that return a variable number
        if levels is not None and int(levels) != len(layer_dims):
            raise ValueError(
                f"backbone declares {levels} feature levels but {len(layer_dims)} layer widths {layer_dims}"
            )
        self.pyramid = PYRAMIDS.build(_with_defaults(PYRAMIDS, pyramid, in_dims=layer_dims, dim=self.dim))
        self.fusion = FUSIONS.build(_with_defaults(FUSIONS, fusion, in_dims=tuple(self.pyramid.out_dims), dim=self.dim))
        if not -len(self.pyramid.out_dims) <= target_level < len(self.pyramid.out_dims):
            raise ValueError(
                f"target_level {target_level} does not name one of the {len(self.pyramid.out_dims)} pyramid levels"
            )
        self.target_level = target_level

    def _build_decoder(
        self,
        decoder: Mapping[str, Any],
        query_position: bool,
        target_position: bool,
        position: Mapping[str, Any] | str | None,
        position_freqs: int,
    ) -> None:
        """The cross-attention decoder and the uv position embedding (built when queries or targets use it)."""
        self.decoder = DECODERS.build(_with_defaults(DECODERS, decoder, dim=self.dim))
        self._decoder_tiles = bool(getattr(self.decoder, "supports_tiling", False))
        self.position: nn.Module | None = None
        if query_position or target_position:
            pos = position if position is not None else {"name": "fourier", "num_freqs": position_freqs}
            self.position = POSITIONS.build(_with_defaults(POSITIONS, pos, dim=self.dim))
        self.query_position = query_position
        self.target_position = target_position

    def _build_heads(
        self, heads: Mapping[str, Mapping[str, Any]], dense_heads: Mapping[str, Mapping[str, Any] | None] | None
    ) -> None:
        """Query heads with what each reads (``head_inputs``), and the dense heads computed in ``encode``."""
        self.heads = nn.ModuleDict()
        self.head_inputs: dict[str, HeadInput] = {}
        for hname, hcfg in to_plain(dict(heads)).items():
            if hcfg is None:  # a head switched off by an override (heads.corr=null)
                continue
            hcfg = dict(hcfg)
            self.head_inputs[hname] = HeadInput.parse(hcfg.pop("input", HeadInput.QC), f"model.heads.{hname}")
            extra: dict[str, Any] = {"dim": self.dim}
            ctor = HEADS.get(hcfg.get("name", ""))
            if _accepts(ctor, "key") and "key" not in hcfg:
                extra["key"] = hname
            self.heads[hname] = HEADS.build(hcfg, **extra)
        self.dense_heads = nn.ModuleDict()
        for dname, dcfg in (to_plain(dict(dense_heads or {}))).items():
            if dcfg is not None:
                self.dense_heads[dname] = HEADS.build(_with_defaults(HEADS, dcfg, dim=self.dim))

    def _build_refiner(self, refiner: Mapping[str, Any] | None) -> None:
        """The optional refiner; it reads the correspondence of a configured head that reads q_c alone."""
        self.refiner: nn.Module | None = None
        if not refiner:
            return
        built = REFINERS.build(_with_defaults(REFINERS, refiner, dim=self.dim, level_dims=tuple(self.pyramid.out_dims)))
        corr_head = getattr(built, "corr_head", None)
        if not isinstance(corr_head, str) or corr_head not in self.heads:
            raise ValueError(
                f"model.refiner reads the correspondence of head '{corr_head}', "
                f"which this model does not have (heads: {list(self.heads)})"
            )
        if self.head_inputs[corr_head] is not HeadInput.QC:
            raise ValueError(
                f"model.refiner reads head '{corr_head}' from q_c alone, but its input is "
                f"'{self.head_inputs[corr_head]}'"
            )
        self.refiner = built

    def _build_matcher(self, matcher: Mapping[str, Any] | None) -> None:
        """The optional matcher, checked against the heads that read its output (and the dense depth cue)."""
        self.matcher: Any = None  # a MATCHERS component (duck-typed: level, log_scale, embed_targets)
        if matcher:
            self.matcher = MATCHERS.build(
                _with_defaults(MATCHERS, matcher, dim=self.dim, level_dims=tuple(self.pyramid.out_dims))
            )
        wants_match = [h for h, src in self.head_inputs.items() if src.needs_matcher]
        if wants_match and self.matcher is None:
            raise ValueError(
                f"head(s) {wants_match} read the match ({HeadInput.QC_MATCH} / {HeadInput.QC_DEPTH_CUE}) but the "
                f"model has no matcher: set model.matcher (e.g. {{name: global_match}}) or give the head another input"
            )
        wants_cue = [h for h, src in self.head_inputs.items() if src is HeadInput.QC_DEPTH_CUE]
        if wants_cue and "depth" not in self.dense_heads:
            raise ValueError(
                f"head(s) {wants_cue} read '{HeadInput.QC_DEPTH_CUE}' (the dense depth map at the match) but the "
                f"model has no dense head 'depth': set model.dense_heads.depth={{name: dense_depth}}"
            )

    def _build_camera_head(self, camera_head: Mapping[str, Any] | None) -> None:
        """The optional camera head on the backbone's camera tokens."""
        self.camera_head = (
            HEADS.build(_with_defaults(HEADS, camera_head, dim_in=self.backbone.camera_dim)) if camera_head else None
        )
        if getattr(self.camera_head, "match_motion", None) is not None and self.matcher is None:
            raise ValueError("model.camera_head.match_motion reads the matcher's keys, but model.matcher is null")

    def precision_groups(self) -> dict[str, list[nn.Module]]:
        """How the parts run in a bf16 region (``uq4r.runtime.precision.inference_precision``): group -> modules.

        "backbone": run under autocast, or kept fp32 when too narrow to gain (the backbone's
        ``embed_dim``, see ``uq4r.runtime.precision``); "fp32": autocast off, float32 in and out (camera head,
        dense heads, position embedding); "query_heads": float32 out, their MLP trunks' hidden
        layers in bf16; "bf16_out": bf16 weights, bf16 results (pyramid, fusion); "fp32_out": bf16
        weights, float32 results (decoder, refiner). Parts in no group (the matcher) run under autocast.
        """
        fp32: list[nn.Module] = [*self.dense_heads.values()]
        fp32 += [m for m in (self.camera_head, self.position) if m is not None]
        return {
            "backbone": [self.backbone],
            "fp32": fp32,
            "query_heads": list(self.heads.values()),
            "bf16_out": [self.pyramid, self.fusion],
            "fp32_out": [m for m in (self.decoder, self.refiner) if m is not None],
        }

    # -- encoding -----------------------------------------------------------------------
    def _camera_match_inputs(self, pyramid: list[Tensor], match: dict[str, Tensor]) -> dict[str, Any]:
        """{} or, for a camera head with ``match_motion``, the matcher's keys (B, T, h, w, c) and temperature."""
        if getattr(self.camera_head, "match_motion", None) is None or self.matcher is None:
            return {}
        level = pyramid[self.matcher.level]
        keys = match["keys"].reshape(*match["keys"].shape[:2], level.shape[-2], level.shape[-1], -1)
        return {"match_keys": keys, "match_scale": self.matcher.log_scale.exp()}

    def encode(self, images: Tensor, dense_only: bool = False) -> EncodedClip:
        """images (B, T, 3, H, W) in [0, 1] -> EncodedClip (independent of any query).

        ``dense_only`` skips the camera head and the matcher's target embedding (no cameras, no
        ``match``): the training step's extra single-view depth images need only the dense heads.
        """
        images = prepare_images(images, param_dtype(self))  # uint8 / float64 / range rules: uq4r/runtime/inputs.py
        feats: BackboneOutput = self.backbone(images)
        pyramid = self.pyramid(feats.layers)
        # M_t: the deepest level (the paper's); tiny configs may attend to a finer one
        level = pyramid[self.target_level]  # (B, D, T, h, w)
        B, D, T, h, w = level.shape
        targets = level.permute(0, 2, 3, 4, 1).reshape(B, T, h * w, D)
        if self.target_position:
            assert self.position is not None  # built when query_position or target_position is set
            targets = targets + self.position(token_centres(h, w, targets.device)).to(targets.dtype)
        match = self.matcher.embed_targets(pyramid, images) if self.matcher is not None and not dense_only else {}
        cameras = (
            self.camera_head(feats.camera, **self._camera_match_inputs(pyramid, match))
            if self.camera_head is not None and not dense_only
            else []
        )
        if cameras:  # view 0's camera is the world: the identity by construction (heads/camera.py says why)
            cameras = [rebase_to_first_view(c) for c in cameras]
        dense: dict[str, Tensor] = {}
        for dname, head in self.dense_heads.items():
            out = head(pyramid)
            for k, v in out.items():  # one output keeps the head's name; several get "<head>_<key>"
                dense[dname if len(out) == 1 else f"{dname}_{k}"] = v
        return EncodedClip(
            pyramid=pyramid,
            targets=targets,
            cameras=list(cameras),
            camera_tokens=feats.camera,
            image_size=(images.shape[-2], images.shape[-1]),
            dense=dense,
            match=match,
        )

    # -- querying -----------------------------------------------------------------------
    def query(
        self,
        enc: EncodedClip,
        uv: Tensor,
        s: Tensor | int,
        t: Tensor | int,
        chunk_size: int | None = None,
        heads: Sequence[str] | None = None,
    ) -> QueryOutput:
        """uv (B, Q, 2) normalized source coords, s/t (B, Q) view indices (or ints) -> QueryOutput.

        Queries may mix (s, t) pairs. They are decoded in chunks of ``chunk_size`` (default
        the model's) to bound peak memory; chunking does not change the results.
        ``heads`` restricts decoding to the named heads; when none of them reads ``q_c``
        (e.g. ``heads=["depth"]``) the cross-attention decoder is skipped entirely.
        """
        uv, s, t = self._check_query(enc, uv, s, t)
        heads = self._check_heads(heads)
        self._check_encoding_dtype(enc)
        Q = uv.shape[1]
        if Q == 0:
            # run one dummy query so every head reports its keys, then keep none
            out = self._query_chunk(
                enc, uv.new_zeros(uv.shape[0], 1, 2), s.new_zeros(s.shape[0], 1), t.new_zeros(t.shape[0], 1), heads
            )
            return out.map(lambda x: x[:, :0])
        chunk = int(chunk_size or self.chunk_size)
        if chunk < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk}")
        # peak = the earlier chunks' outputs + one chunk's working set (or the outputs twice
        # while concatenating), lower than writing into full-size buffers up front
        outs = [
            self._query_chunk(enc, uv[:, i : i + chunk], s[:, i : i + chunk], t[:, i : i + chunk], heads)
            for i in range(0, Q, chunk)
        ]
        return QueryOutput.cat(outs)

    def query_dense(
        self,
        enc: EncodedClip,
        s: Tensor | int,
        t: Tensor | int,
        stride: int = 1,
        chunk_size: int | None = None,
        heads: Sequence[str] | None = None,
    ) -> QueryOutput:
        """Dense grid of pixel-centre queries every ``stride`` pixels -> tensors (B, Hs, Ws, ...)."""
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        H, W = enc.image_size
        B = enc.batch_size
        device = enc.targets.device
        uv = geometry.pixel_grid(H, W, stride, device=device)[None].expand(B, -1, -1)
        Q = uv.shape[1]
        s = self._expand_index(s, B, Q, device, "s")
        t = self._expand_index(t, B, Q, device, "t")
        out = self.query(enc, uv, s, t, chunk_size, heads)
        hs, ws = math.ceil(H / stride), math.ceil(W / stride)
        return out.map(lambda x: x.reshape(B, hs, ws, *x.shape[2:]))

    def forward(self, images: Tensor, uv: Tensor, s: Tensor, t: Tensor) -> tuple[EncodedClip, QueryOutput]:
        """Encode then query in one call (training convenience) -> (EncodedClip, QueryOutput)."""
        enc = self.encode(images)
        return enc, self.query(enc, uv, s, t)

    def _check_heads(self, heads: Sequence[str] | None) -> list[str]:
        if heads is None:
            return list(self.heads)
        unknown = [h for h in heads if h not in self.heads]
        if unknown:
            raise KeyError(f"unknown head(s) {unknown}; this model's heads: {list(self.heads)}")
        return list(heads)

    def _query_chunk(self, enc: EncodedClip, uv: Tensor, s: Tensor, t: Tensor, heads: list[str]) -> QueryOutput:
        # On CPU the per-query stages run on cache-sized tiles of ``tile_size`` queries (a whole
        # chunk's activations overflow the cache; figures: docs/architecture.md). Accelerators
        # take the chunk whole: small tiles would only add kernel launches. Results never change.
        tile = self.tile_size if uv.device.type == "cpu" else None
        q_s = self._tiled(tile, lambda u, v: self._source_query(enc, u, v), uv, s)
        needs_qc = any(self.head_inputs[h].needs_qc for h in heads)
        q_c = None
        if needs_qc:
            extra = {"tile_size": tile} if self._decoder_tiles else {}
            q_c = self.decoder(q_s, t, enc.targets, **extra)
            if self.refiner is not None:
                q_c = self._tiled(tile, lambda c, u, a, b: self._refine(enc, c, u, a, b), q_c, uv, s, t)
        if q_c is None:
            return self._tiled(tile, lambda a, u, v, w: self._run_heads(a, None, heads, enc, u, v, w), q_s, uv, s, t)
        return self._tiled(tile, lambda a, c, u, v, w: self._run_heads(a, c, heads, enc, u, v, w), q_s, q_c, uv, s, t)

    def _refine(self, enc: EncodedClip, q_c: Tensor, uv: Tensor, s: Tensor, t: Tensor) -> Tensor:
        """q_c (B, Q, D) -> q_c updated from local correlations around the corr head's estimate."""
        refiner = self.refiner
        assert refiner is not None  # _refine is only called with a refiner
        head = str(refiner.corr_head)  # a head name, checked in __init__
        out = self.heads[head](q_c)
        u_t = out if isinstance(out, Tensor) else out[head]
        return refiner(q_c, enc.pyramid, uv, s, t, u_t)

    @staticmethod
    def _sample_dense(enc: EncodedClip, uv: Tensor, s: Tensor) -> dict[str, Tensor]:
        """enc.dense maps (B, T, h, w) -> their logs bilinearly sampled at (uv, s): {key: (B, Q)}."""
        if not enc.dense:
            raise ValueError(
                f"a head reads '{HeadInput.QS_DENSE}' but the model has no dense heads (model.dense_heads)"
            )
        return {k: sample_views(torch.log(v.clamp_min(1e-6))[:, None], uv, s)[..., 0] for k, v in enc.dense.items()}

    def _source_query(self, enc: EncodedClip, uv: Tensor, s: Tensor) -> Tensor:
        """uv (B, Q, 2), s (B, Q) -> q_s (B, Q, D): pyramid samples of view s, fusion, position."""
        q_s = self.fusion([sample_views(level, uv, s) for level in enc.pyramid])
        if self.query_position:
            assert self.position is not None  # built when query_position or target_position is set
            q_s = q_s + self.position(uv).to(q_s.dtype)
        return q_s

    def _run_heads(
        self, q_s: Tensor, q_c: Tensor | None, heads: list[str], enc: EncodedClip, uv: Tensor, s: Tensor, t: Tensor
    ) -> QueryOutput:
        """Each named head on what its ``input`` reads (``_HEAD_READERS``) -> QueryOutput of their outputs."""
        match = None
        if q_c is not None and self.matcher is not None:
            q_c, match = self.matcher(q_c, enc.pyramid, uv, s, t, enc.match or None)
        ctx = _HeadContext(self, enc, q_s, q_c, match, uv, s, t)
        results: dict[str, Tensor] = {}
        for name in heads:
            out = self.heads[name](*_HEAD_READERS[self.head_inputs[name]](ctx))
            results.update({name: out} if isinstance(out, Tensor) else out)
        return QueryOutput.from_dict(results)

    @staticmethod
    def _tiled(tile: int | None, fn: Callable[..., Any], *xs: Tensor) -> Any:
        """Apply ``fn`` to query-axis tiles of ~``tile`` queries of ``xs`` (each (B, Q, ...)); concatenate the results."""
        Q = xs[0].shape[1]
        rows = Q if tile is None else max(1, tile // xs[0].shape[0])
        if rows >= Q:
            return fn(*xs)
        outs = [fn(*(x[:, i : i + rows] for x in xs)) for i in range(0, Q, rows)]
        return QueryOutput.cat(outs) if isinstance(outs[0], QueryOutput) else torch.cat(outs, dim=1)

    # -- validation -----------------------------------------------------------------------
    @staticmethod
    def _expand_index(idx: Tensor | int, B: int, Q: int, device, name: str) -> Tensor:
        if isinstance(idx, int):
            return torch.full((B, Q), idx, dtype=torch.long, device=device)
        if not isinstance(idx, Tensor):
            raise ValueError(f"{name} must be an int or an integer tensor, got {type(idx).__name__}")
        if idx.ndim == 0:
            return idx.long().expand(B, Q).to(device)
        if idx.ndim == 1 and idx.shape[0] == B:
            return idx.long()[:, None].expand(B, Q).to(device)
        raise ValueError(
            f"{name} for dense queries must be an int, a scalar or (B,)={B} tensor, got shape {tuple(idx.shape)}"
        )

    def _check_encoding_dtype(self, enc: EncodedClip) -> None:
        # a bf16 region keeps the pyramid in bf16 (uq4r.runtime.precision); a plain call cannot read it
        if not enc.pyramid or torch.is_autocast_enabled(enc.pyramid[0].device.type):
            return
        have = enc.pyramid[0].dtype
        want = param_dtype(self.fusion)
        if have != want:
            raise ValueError(
                f"the clip was encoded with a {have} pyramid but the model's fusion weights are {want}: query a clip "
                f"in the precision it was encoded in (inside the same uq4r.runtime.precision.inference_precision region)"
            )

    def _check_query(
        self, enc: EncodedClip, uv: Tensor, s: Tensor | int, t: Tensor | int
    ) -> tuple[Tensor, Tensor, Tensor]:
        B, T = enc.batch_size, enc.num_views
        if not isinstance(uv, Tensor) or uv.ndim != 3 or uv.shape[0] != B or uv.shape[2] != 2:
            shape = tuple(uv.shape) if isinstance(uv, Tensor) else type(uv).__name__
            raise ValueError(f"uv must be (B, Q, 2) with B={B}, got {shape}")
        if uv.is_floating_point() is False:
            raise ValueError(f"uv must be floating point normalized coordinates, got dtype {uv.dtype}")
        if not torch.isfinite(uv).all():
            raise ValueError("uv contains NaN or inf")
        Q = uv.shape[1]
        out = []
        for name, idx in (("s", s), ("t", t)):
            if isinstance(idx, int):
                idx = torch.full((B, Q), idx, dtype=torch.long, device=uv.device)
            if not isinstance(idx, Tensor) or idx.shape != (B, Q):
                shape = tuple(idx.shape) if isinstance(idx, Tensor) else type(idx).__name__
                raise ValueError(f"{name} must be (B, Q) = ({B}, {Q}) view indices, got {shape}")
            if idx.is_floating_point() or idx.dtype == torch.bool:
                raise ValueError(f"{name} must hold integer view indices, got dtype {idx.dtype}")
            if Q and (int(idx.min()) < 0 or int(idx.max()) >= T):
                raise ValueError(
                    f"{name} must lie in [0, {T}) for a clip of {T} views, got range [{int(idx.min())}, {int(idx.max())}]"
                )
            out.append(idx.long().to(uv.device))
        return uv, out[0], out[1]

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> UniQuery4R:
        """Build from the ``model`` node of a config (plain dict or OmegaConf)."""
        cfg = dict(to_plain(cfg))
        accepted = set(inspect.signature(cls.__init__).parameters) - {"self"}
        bad = sorted(set(cfg) - accepted)
        if bad:
            raise KeyError(f"unknown model config key(s) {bad}; accepted keys: {sorted(accepted)}")
        return cls(**cfg)

    def num_parameters(self, trainable_only: bool = False) -> int:
        """Number of (trainable) parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)


@dataclass(frozen=True)
class _HeadContext:
    """What one tile's heads may read: q_s, q_c (None when no head needs it), the match, the queries."""

    model: UniQuery4R
    enc: EncodedClip
    q_s: Tensor
    q_c: Tensor | None
    match: dict[str, Tensor] | None
    uv: Tensor
    s: Tensor
    t: Tensor


def _depth_cue(c: _HeadContext) -> Tensor:
    """(B, Q, 3): dense log depth at (uv, view s), at the match in view t, and their change."""
    assert c.match is not None  # _build_matcher checked that the model has a matcher
    # one log of the dense maps and one sampling pass for both ends of the match
    both = c.model._sample_dense(c.enc, torch.cat([c.uv, c.match["uv"].to(c.uv.dtype)], 1), torch.cat([c.s, c.t], 1))
    d_s, d_t = both["depth"].split(c.uv.shape[1], dim=1)
    return torch.stack([d_s, d_t, d_t - d_s], dim=-1)


# the positional arguments a head gets for each input kind (HeadInput documents them)
_HEAD_READERS: dict[HeadInput, Callable[[_HeadContext], tuple[Any, ...]]] = {
    HeadInput.QC: lambda c: (c.q_c,),
    HeadInput.QC_MATCH: lambda c: (c.q_c, c.match),
    HeadInput.QC_UV: lambda c: (c.q_c, c.uv),
    HeadInput.QC_DEPTH_CUE: lambda c: (c.q_c, _depth_cue(c)),
    HeadInput.QS: lambda c: (c.q_s,),
    HeadInput.QS_DENSE: lambda c: (c.q_s, c.model._sample_dense(c.enc, c.uv, c.s)),
}


def _with_defaults(registry, cfg: Mapping[str, Any] | str, **defaults: Any) -> dict[str, Any]:
    """Fill in derived kwargs (widths) that the component accepts and the config left out."""
    cfg = {"name": cfg} if isinstance(cfg, str) else dict(to_plain(cfg))
    ctor = registry.get(cfg.get("name", ""))
    for k, v in defaults.items():
        if k not in cfg and _accepts(ctor, k):
            cfg[k] = v
    return cfg
