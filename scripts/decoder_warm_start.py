"""The decoders file the shipped [appearance] runs started from (``--init``).

- scene: the Scene Gaussian Decoder's weights of ``--from`` (the decoders of [train-gush3r])
  under this version's scene settings (the layout is the same; the activation ranges, the
  scale floor and the initial opacity are the current defaults, so the same raw outputs
  start from other scales);
- human: a fresh Human Gaussian Decoder (``--seed``; the pixel branch, or the switches
  given) whose head's last layer is zero: every vertex starts at the colour its appearance
  memory holds, at the initial opacity and scale.

    git show e69dc20:gush3r/weights/gush3r-tiny.safetensors > before.safetensors
    python scripts/decoder_warm_start.py --from before.safetensors --out warm.safetensors
    python scripts/decoder_warm_start.py --from before.safetensors --out warm-nomem.safetensors \\
        --set memory=false
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _flag(text: str) -> tuple[str, bool]:
    name, _, value = text.partition("=")
    if value.lower() not in ("true", "false"):
        raise argparse.ArgumentTypeError(f"--set {text}: give NAME=true or NAME=false")
    return name, value.lower() == "true"


def warm_start(source: Path, out: Path, seed: int = 0, human: dict | None = None) -> Path:
    import torch

    from gush3r.decoders.human import HumanDecoderConfig, HumanGaussianDecoder
    from gush3r.decoders.scene import SceneDecoderConfig, SceneGaussianDecoder
    from gush3r.decoders.weights import load_decoders, save_decoders

    sd, hd, meta = load_decoders(source)
    now = SceneDecoderConfig(token_dims=sd.cfg.token_dims)
    scene = SceneGaussianDecoder(replace(sd.cfg, ranges=now.ranges))
    scene.load_state_dict(sd.state_dict())
    torch.manual_seed(seed)
    hcfg = HumanDecoderConfig(token_dim=hd.cfg.token_dim, human_dim=hd.cfg.human_dim,
                              **(human or {}))
    person = HumanGaussianDecoder(hcfg)
    with torch.no_grad():
        person.head[-1].weight.zero_()
        person.head[-1].bias.zero_()
    info = {"warm_start": {"from": source.name, "seed": seed, "human": human or {}}}
    return save_decoders(scene, person, out, half=False, reconstructor=meta["reconstructor"],
                         info=info)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--from", dest="source", type=Path, required=True,
                   help="a decoders file (its scene decoder's weights are taken)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="flags", type=_flag, action="append", default=[],
                   help="a Human Gaussian Decoder switch: memory=false, cross_attention=false, "
                        "pixels=false")
    a = p.parse_args()
    path = warm_start(a.source, a.out, a.seed, dict(a.flags))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
