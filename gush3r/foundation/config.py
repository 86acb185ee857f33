"""Configuration of the Human3R-family model (one dataclass, every layout).

The field names are ours; :meth:`Human3RConfig.from_official` maps the keyword arguments of the
official ``ARCroco3DStereoConfig`` (and of the DINOv2 builder) onto them, so an official
checkpoint's ``args.model`` string or a golden file's ``config`` rebuilds the same layout.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from gush3r.configs import config_from_dict, config_to_dict

#: DINOv2 hub backbones: name -> (width, depth, heads). All use patch 14, a 37x37 position grid
#: (img_size 518), LayerScale, an MLP FFN and no register tokens.
DINOV2_BACKBONES: dict[str, tuple[int, int, int]] = {
    "dinov2_vits14": (384, 12, 6),
    "dinov2_vitb14": (768, 12, 12),
    "dinov2_vitl14": (1024, 24, 16),
    "dinov2_vitg14": (1536, 40, 24),
}


@dataclass(frozen=True)
class BodyHeadLayout:
    """What the body head regresses, fixed by the body model it was trained for.

    Attributes:
        model: ``"smplx"`` (the released Human3R models) or ``"anny"`` (our ``tiny`` preset).
        n_joints: rotations regressed in 6D (53 for Human3R's SMPL-X: root, 21 body, 2x15 hand,
            jaw; Anny: its bone count).
        n_shape: shape coefficients (SMPL-X betas 10; Anny phenotypes 6).
        n_expression: expression coefficients (SMPL-X 10; Anny 0).
    """

    model: str = "smplx"
    n_joints: int = 53
    n_shape: int = 10
    n_expression: int = 10

    def __post_init__(self) -> None:
        if self.model not in ("smplx", "anny"):
            raise ValueError(f"BodyHeadLayout.model must be 'smplx' or 'anny', got {self.model!r}")
        if self.n_joints < 1 or self.n_shape < 1 or self.n_expression < 0:
            raise ValueError(f"bad body head layout {self}")


#: Human3RConfig fields that set how detections and tracks are decided, not the weights' layout
INFERENCE_RULES = ("det_threshold", "nms_kernel", "match_threshold", "match_dustbin",
                   "match_iters")
#: the fields that change no weight's shape (the inference rules and the human branch's input
#: size)
WEIGHTLESS = (*INFERENCE_RULES, "mhmr_img_res")


@dataclass(frozen=True)
class Human3RConfig:
    """Every number that fixes the architecture (and so the state-dict layout).

    CUT3R part: a ViT encoder (``enc_*``, patch ``patch_size``, 2D RoPE with base ``rope_base``),
    two interleaved decoders of ``dec_depth`` blocks (image stream ``dec_heads`` heads, state
    ``state_dec_heads`` heads) over ``state_size`` state tokens, a pose memory of
    ``local_mem_size`` slots, DPT heads (``dpt_*``). Human part: a DINOv2-style backbone
    (``dino_*``) at ``mhmr_img_res`` square input, detection, the human-token fusion and the body
    head (``body``).

    ``enc_rope_fp16``: the official encoder (``croco/models/blocks.py``) casts q and k to float16
    before applying RoPE and back afterwards; the decoders do not. Keeping this reproduces the
    official numbers; our own presets turn it off.
    """

    patch_size: int = 16
    img_size: tuple[int, int] = (512, 512)
    enc_dim: int = 1024
    enc_depth: int = 24
    enc_heads: int = 16
    dec_dim: int = 768
    dec_depth: int = 12
    dec_heads: int = 12
    state_dec_heads: int = 16
    state_size: int = 768
    local_mem_size: int = 256
    mem_depth: int = 2
    ray_enc_depth: int = 2
    ray_enc_heads: int = 16
    mlp_ratio: float = 4.0
    rope_base: float = 100.0
    enc_rope_fp16: bool = True
    dino_dim: int = 384
    dino_depth: int = 12
    dino_heads: int = 6
    dino_patch: int = 14
    dino_pos_grid: int = 37
    dino_interpolate_offset: float = 0.1
    mhmr_img_res: int = 672
    dpt_feature_dim: int = 256
    dpt_last_dim: int = 128
    dpt_layer_dims: tuple[int, int, int, int] = (96, 192, 384, 768)
    body: BodyHeadLayout = field(default_factory=BodyHeadLayout)
    det_threshold: float = 0.3
    nms_kernel: int = 3
    match_threshold: float = 0.2
    match_dustbin: float = -10.0
    match_iters: int = 20

    def __post_init__(self) -> None:
        problems = []
        for name, dim, heads in (("enc", self.enc_dim, self.enc_heads),
                                 ("dec", self.dec_dim, self.dec_heads),
                                 ("state_dec", self.dec_dim, self.state_dec_heads),
                                 ("ray_enc", self.enc_dim, self.ray_enc_heads),
                                 ("mem", 2 * self.dec_dim, self.dec_heads),
                                 ("dino", self.dino_dim, self.dino_heads)):
            if dim % heads:
                problems.append(f"{name} width {dim} is not divisible by {heads} heads")
            elif name in ("enc", "dec", "state_dec") and (dim // heads) % 4:
                problems.append(f"{name} head width {dim // heads} must be a multiple of 4 "
                                "(2D RoPE rotates pairs in two halves)")
        if self.mhmr_img_res % self.dino_patch:
            problems.append(f"mhmr_img_res {self.mhmr_img_res} is not a multiple of the DINOv2 "
                            f"patch {self.dino_patch}")
        if self.dec_depth < 1 or self.enc_depth < 1 or self.dino_depth < 1:
            problems.append("depths must be >= 1")
        if len(self.dpt_layer_dims) != 4:
            problems.append("dpt_layer_dims needs 4 entries")
        if problems:
            raise ValueError("invalid Human3RConfig: " + "; ".join(problems))

    @property
    def dino_grid(self) -> int:
        """Side of the DINOv2 token grid at ``mhmr_img_res``."""
        return self.mhmr_img_res // self.dino_patch

    @property
    def hooks(self) -> tuple[int, int, int, int]:
        """Indices into [encoder output, decoder block 1..D] that feed the DPT heads."""
        D = self.dec_depth
        return (0, D * 2 // 4, D * 3 // 4, D)

    def layout(self) -> "Human3RConfig":
        """This config with the settings that change no weight at their defaults: the
        inference rules (``det_threshold``, ``nms_kernel``, ``match_*``) and the human
        branch's input size ``mhmr_img_res`` (the DINOv2 position embeddings are interpolated
        to any grid). Two configs with one layout load each other's weights."""
        return self.with_defaults(WEIGHTLESS)

    def with_defaults(self, fields: tuple[str, ...]) -> "Human3RConfig":
        """This config with ``fields`` at their dataclass defaults."""
        return dataclasses.replace(self, **{f: Human3RConfig.__dataclass_fields__[f].default
                                            for f in fields})

    def replace(self, **changes: Any) -> "Human3RConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain types (JSON-safe), for checkpoints and model cards."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Human3RConfig":
        """The inverse of :meth:`to_dict`; unknown fields are refused naming them."""
        return config_from_dict(cls, d)

    @classmethod
    def from_official(cls, arcroco: dict[str, Any], dinov2: dict[str, Any] | None = None,
                      dpt_overrides: dict[str, Any] | None = None) -> "Human3RConfig":
        """Layout of an official ``ARCroco3DStereoConfig(**arcroco)`` model.

        Args:
            arcroco: the official keyword arguments (``enc_embed_dim``, ``dec_depth``,
                ``state_size``, ``backbone``, ``mhmr_img_res`` ...). Missing ones take the
                official defaults (``state_dec_num_heads`` 16, ``local_mem_size`` 256 ...).
            dinov2: keyword arguments of a custom ``DinoVisionTransformer`` when ``backbone``
                is not a hub name (the golden files' ``dinov2_tiny``).
            dpt_overrides: ``feature_dim`` / ``last_dim`` / ``layer_dims`` replacing the
                hard-coded DPT widths (only the golden files use this).
        """
        a = dict(arcroco)
        if a.get("output_mode", "pts3d+pose+smpl") != "pts3d+pose+smpl":
            raise ValueError("only output_mode 'pts3d+pose+smpl' is Human3R, got "
                             f"{a['output_mode']!r}")
        if a.get("head_type", "dpt") != "dpt":
            raise ValueError(f"only head_type 'dpt' is supported, got {a['head_type']!r}")
        if str(a.get("pos_embed", "RoPE100")).startswith("RoPE") is False:
            raise ValueError(f"only RoPE position embeddings are supported, got {a['pos_embed']!r}")
        if a.get("state_pe", "2d") != "2d":
            raise ValueError(f"only state_pe '2d' is supported, got {a['state_pe']!r}")
        for flag in ("rgb_head", "pose_head", "msk_head"):
            if not a.get(flag, True):
                raise ValueError(f"official config has {flag}=False; Human3R layouts need it")
        backbone = a.get("backbone", "dinov2_vitl14")
        if dinov2 is not None:
            dino = (int(dinov2["embed_dim"]), int(dinov2["depth"]), int(dinov2["num_heads"]))
            patch = int(dinov2.get("patch_size", 14))
            grid = int(dinov2.get("img_size", 518)) // patch
            offset = float(dinov2.get("interpolate_offset", 0.1))
            if dinov2.get("num_register_tokens", 0):
                raise ValueError("DINOv2 register tokens are not part of Human3R")
        elif backbone in DINOV2_BACKBONES:
            dino, patch, grid, offset = DINOV2_BACKBONES[backbone], 14, 37, 0.1
        else:
            raise ValueError(f"unknown DINOv2 backbone {backbone!r}; known: "
                             f"{sorted(DINOV2_BACKBONES)}")
        img_size = a.get("img_size", (512, 512))
        if isinstance(img_size, int):
            img_size = (img_size, img_size)
        dpt = dict(dpt_overrides or {})
        pos_embed = str(a.get("pos_embed", "RoPE100"))
        return cls(
            patch_size=int(a.get("patch_size", 16)),
            img_size=tuple(int(x) for x in img_size),
            enc_dim=int(a.get("enc_embed_dim", 768)),
            enc_depth=int(a.get("enc_depth", 12)),
            enc_heads=int(a.get("enc_num_heads", 12)),
            dec_dim=int(a.get("dec_embed_dim", 512)),
            dec_depth=int(a.get("dec_depth", 8)),
            dec_heads=int(a.get("dec_num_heads", 16)),
            state_dec_heads=int(a.get("state_dec_num_heads", 16)),
            state_size=int(a.get("state_size", 324)),
            local_mem_size=int(a.get("local_mem_size", 256)),
            ray_enc_depth=int(a.get("ray_enc_depth", 2)),
            mlp_ratio=float(a.get("mlp_ratio", 4)),
            rope_base=float(pos_embed[len("RoPE"):]),
            enc_rope_fp16=True,
            dino_dim=dino[0], dino_depth=dino[1], dino_heads=dino[2],
            dino_patch=patch, dino_pos_grid=grid, dino_interpolate_offset=offset,
            mhmr_img_res=int(a.get("mhmr_img_res") or 896),
            dpt_feature_dim=int(dpt.get("feature_dim", 256)),
            dpt_last_dim=int(dpt.get("last_dim", 128)),
            dpt_layer_dims=tuple(int(x) for x in dpt.get("layer_dims", (96, 192, 384, 768))),
            body=BodyHeadLayout(),
        )
