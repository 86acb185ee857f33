"""Named layouts of the Human3R family.

Released (their numbers from the official state-dict manifests and training config, see
``docs/foundation.md``): CUT3R ViT-L encoder (1024 wide, 24 blocks, 16 heads), decoders 768 wide
x 12 blocks (12 heads image stream, 16 heads state), 768 state tokens, a 256-slot pose memory,
DPT heads 256/128, SMPL-X body head; they differ in the DINOv2 backbone and its input size:

========  ===============  =========
preset    DINOv2           MHMR size
========  ===============  =========
``672S``  ViT-S/14 (384)   672
``672B``  ViT-B/14 (768)   672
``672L``  ViT-L/14 (1024)  672
``896L``  ViT-L/14 (1024)  896
========  ===============  =========

``tiny``: ours, small enough to train and run on two CPU cores (about 3 M parameters; 256 px
network images, 224 px human-branch input), with an Anny body head (104 bones, 6 phenotypes)
because our synthetic training data has Anny bodies. It uses plain float32 RoPE.
"""

from __future__ import annotations

from gush3r.body.anny import ANNY_NUM_BONES, ANNY_PHENOTYPES
from gush3r.foundation.config import DINOV2_BACKBONES, BodyHeadLayout, Human3RConfig


def _released(backbone: str, res: int) -> Human3RConfig:
    dim, depth, heads = DINOV2_BACKBONES[backbone]
    return Human3RConfig(
        patch_size=16, img_size=(512, 512), enc_dim=1024, enc_depth=24, enc_heads=16,
        dec_dim=768, dec_depth=12, dec_heads=12, state_dec_heads=16, state_size=768,
        local_mem_size=256, ray_enc_depth=2, rope_base=100.0, enc_rope_fp16=True,
        dino_dim=dim, dino_depth=depth, dino_heads=heads, mhmr_img_res=res,
        body=BodyHeadLayout("smplx", 53, 10, 10))


TINY = Human3RConfig(
    patch_size=16, img_size=(224, 224), enc_dim=128, enc_depth=4, enc_heads=2,
    dec_dim=96, dec_depth=4, dec_heads=3, state_dec_heads=3, state_size=64,
    local_mem_size=32, mem_depth=1, ray_enc_depth=1, ray_enc_heads=2, rope_base=100.0,
    enc_rope_fp16=False, dino_dim=64, dino_depth=3, dino_heads=2,
    # the human branch at 224 px: 16 x 16 DINOv2 cells of 16 network pixels (at 112 px a head
    # was 3-6 pixels of the branch's input and a cell 32 network pixels, so the 3 x 3 NMS
    # suppressed any head within one cell, 32 px, of another); the prior then takes 61 ms a
    # frame instead of 50 (benchmarks/prior_variants.py). The 3 x 3 NMS and the 0.3 threshold
    # scored the best F1 on 12 validation sequences (against no NMS, thresholds 0.05-0.7)
    mhmr_img_res=224,
    dpt_feature_dim=32, dpt_last_dim=16, dpt_layer_dims=(16, 32, 48, 64),
    body=BodyHeadLayout("anny", ANNY_NUM_BONES, len(ANNY_PHENOTYPES), 0),
    nms_kernel=3)

PRESETS: dict[str, Human3RConfig] = {
    "672S": _released("dinov2_vits14", 672),
    "672B": _released("dinov2_vitb14", 672),
    "672L": _released("dinov2_vitl14", 672),
    "896L": _released("dinov2_vitl14", 896),
    "tiny": TINY,
}

#: network-image long edge each preset is meant to run at
PRESET_IMAGE_SIZE: dict[str, int] = {"672S": 512, "672B": 512, "672L": 512, "896L": 512,
                                     "tiny": 256}


def preset(name: str) -> Human3RConfig:
    """The configuration of a named preset."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown Human3R preset {name!r}; known: {sorted(PRESETS)}") from None


def preset_name_of(cfg: Human3RConfig) -> str | None:
    """The name of the preset whose layout ``cfg`` is (None for another layout); what changes
    no weight (the inference rules a file carries, the human branch's input size) does not
    count, so the older ``tiny`` file (112 px, 3 x 3 NMS) is still ``tiny``."""
    from gush3r.foundation.config import INFERENCE_RULES

    exact = cfg.with_defaults(INFERENCE_RULES)
    name = next((n for n, c in PRESETS.items() if c.with_defaults(INFERENCE_RULES) == exact),
                None)
    if name is not None:
        return name
    # a preset's weights at another human-branch size (672L and 896L differ only there, so
    # this names one only when exactly one fits)
    fits = [n for n, c in PRESETS.items() if c.layout() == cfg.layout()]
    return fits[0] if len(fits) == 1 else None


def image_size_for(cfg: Human3RConfig) -> int:
    """The network-image long edge a layout is meant to run at (512 for unnamed layouts)."""
    return PRESET_IMAGE_SIZE.get(preset_name_of(cfg) or "", 512)
