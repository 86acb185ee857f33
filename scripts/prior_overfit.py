"""How low can the prior's dense head bring one clip's depth error? ([prior-learns], item 3)

Overfits one training clip (the first ``--frames`` frames of a sequence) from the shipped
``tiny`` weights with the prior's task losses, for each variant of the dense head:

- ``base``: the shipped layout and losses;
- ``edges``: the same with the depth-edge loss (``task.w_edges``, log-depth gradients);
- ``base-reinit``: the shipped layout with its three DPT heads re-initialised (the baseline
  for ``wide``, which cannot start from trained DPT weights);
- ``wide``: DPT heads twice as wide (``dpt_feature_dim`` 64, ``dpt_last_dim`` 32), freshly
  initialised, everything else warm.

and prints the clip's median-aligned depth AbsRel (all pixels, smooth pixels, depth-edge
pixels) against the step, beside the floor of a depth that is exact at the token grid's
resolution (the ground truth averaged over 16-pixel tokens and upsampled bilinearly).

    python scripts/prior_overfit.py --data ~/gush3r-data/train/seq_0000000 --steps 100 \\
        --out runs/overfit.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

VARIANTS = ("base", "edges", "base-reinit", "wide")


def edge_pixels(depth: torch.Tensor, valid: torch.Tensor, rel: float = 0.05) -> torch.Tensor:
    """``(T, H, W)`` pixels within one pixel of a relative depth jump above ``rel``."""
    d = torch.where(valid, depth, torch.zeros_like(depth))
    jump = torch.zeros_like(valid)
    for dim in (-1, -2):
        a, b = d.narrow(dim, 1, d.shape[dim] - 1), d.narrow(dim, 0, d.shape[dim] - 1)
        j = (a - b).abs() > rel * torch.minimum(a, b).clamp(min=1e-3)
        pad = [0, 0, 0, 0]
        pad[0 if dim == -1 else 2] = 1
        jump |= F.pad(j, pad) | F.pad(j, [pad[1], pad[0], pad[3], pad[2]])
    return jump & valid


def abs_rel_parts(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
                  edges: torch.Tensor) -> dict[str, float]:
    """Median-aligned (per frame) AbsRel over all, smooth and edge pixels of ``(T, H, W)``."""
    out = {"all": [], "smooth": [], "edge": []}
    for t in range(pred.shape[0]):
        v = valid[t]
        p, g = pred[t], gt[t]
        s = g[v].median() / p[v].median().clamp(min=1e-6)
        err = ((p * s - g).abs() / g.clamp(min=1e-6))
        out["all"].append(float(err[v].mean()))
        out["smooth"].append(float(err[v & ~edges[t]].mean()))
        out["edge"].append(float(err[v & edges[t]].mean()) if (v & edges[t]).any() else 0.0)
    return {k: sum(x) / len(x) for k, x in out.items()}


def token_floor(gt: torch.Tensor, valid: torch.Tensor, patch: int = 16) -> torch.Tensor:
    """The ground truth averaged over ``patch`` x ``patch`` tokens (valid pixels) and
    upsampled bilinearly back: what a head exact at the token grid would give."""
    d = torch.where(valid, gt, torch.zeros_like(gt))[:, None]
    w = F.avg_pool2d(valid[:, None].float(), patch)
    m = F.avg_pool2d(d, patch) / w.clamp(min=1e-6)
    return F.interpolate(m, size=gt.shape[-2:], mode="bilinear", align_corners=False)[:, 0]


def build(variant: str, body):
    from gush3r.foundation import Human3R
    from gush3r.foundation.presets import TINY
    from gush3r.train.prior_run import warm_start

    if variant == "wide":
        net = Human3R(replace(TINY, dpt_feature_dim=64, dpt_last_dim=32), body_model=body)
        ref = Human3R(TINY)
        warm_start(ref, "tiny")
        own = net.state_dict()
        take = {k: v for k, v in ref.state_dict().items()
                if k in own and own[k].shape == v.shape and ".dpt_" not in k}
        net.load_state_dict(take, strict=False)
        return net
    net = Human3R.from_preset("tiny", body_model=body)
    warm_start(net, "tiny")
    if variant == "base-reinit":
        torch.manual_seed(0)
        fresh = Human3R(TINY)
        sd = {k: v for k, v in fresh.state_dict().items() if ".dpt_" in k}
        net.load_state_dict(sd, strict=False)
    return net


def run(variant: str, clip: dict, body, steps: int, every: int, lr: float) -> list[dict]:
    from gush3r.train.prior_task import PriorTask, PriorTaskConfig

    net = build(variant, body).train()
    for name, p in net.named_parameters():
        if name.startswith(("patch_embed_ray_map", "enc_blocks_ray_map", "enc_norm_ray_map",
                            "masked_", "mhmr_masked_")):
            p.requires_grad_(False)
    T = clip["img"].shape[0]
    cfg = PriorTaskConfig(clip_min=T, clip_max=T, w_edges=1.0 if variant == "edges" else 0.0)
    task = PriorTask(net, body, cfg)
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=lr,
                            weight_decay=0.0)
    gt, valid = clip["pts_self"][..., 2], clip["valid"]
    edges = edge_pixels(gt, valid)
    rows = []
    t0 = time.perf_counter()
    for step in range(steps + 1):
        if step % every == 0:
            with torch.no_grad():
                net.eval()
                out = task.run_clip(clip, T)
                net.train()
            rows.append({"variant": variant, "step": step, "seconds": time.perf_counter() - t0,
                         **abs_rel_parts(out["pts_self"][..., 2], gt, valid, edges)})
            print(json.dumps(rows[-1]), flush=True)
        if step == steps:
            break
        loss, _ = task([clip])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="one training sequence folder")
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--every", type=int, default=25)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    args = ap.parse_args()
    from gush3r.body import AnnyBody
    from gush3r.data.sequence import Sequence
    from gush3r.train.prior_data import ClipSpec, clip_targets

    body = AnnyBody()
    clip = clip_targets(Sequence(args.data), list(range(args.frames)), ClipSpec(
        length=args.frames, image_size=256), body)
    gt, valid = clip["pts_self"][..., 2], clip["valid"]
    floor = abs_rel_parts(token_floor(gt, valid), gt, valid, edge_pixels(gt, valid))
    print(json.dumps({"variant": "token-floor", **floor}))
    rows = [{"variant": "token-floor", "step": None, **floor}]
    for v in args.variants:
        rows += run(v, clip, body, args.steps, args.every, args.lr)
    print("\n| variant | step | AbsRel | smooth | edges |\n|---|---|---|---|---|")
    for r in rows:
        if r["step"] in (None, 0, args.steps):
            print(f"| {r['variant']} | {'-' if r['step'] is None else r['step']} | "
                  f"{r['all']:.3f} | {r['smooth']:.3f} | {r['edge']:.3f} |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
