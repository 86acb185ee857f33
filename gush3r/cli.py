"""The ``gush3r`` command line.

Sub-commands (more come with the reconstruction pipeline):

- ``gush3r demo``: builds a procedural scene, renders it from several views with the CPU
  rasterizer to PNG (colour and depth) and saves it as a 3DGS PLY and a .splat file.
- ``gush3r render SCENE.ply``: renders a 3DGS PLY file (INRIA layout) to PNG.
- ``gush3r info SCENE.ply``: prints what a PLY file holds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 640x480, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def _render_views(gaussians, cameras, out_dir: Path, stem: str, backend: str,
                  background) -> list[Path]:
    from tqdm import tqdm

    from gush3r.io.image import depth_to_image, save_image
    from gush3r.render import rasterize

    written = []
    for i, cam in enumerate(tqdm(cameras, desc="rendering", unit="view", leave=False)):
        with torch.no_grad():
            out = rasterize(gaussians, cam, backend=backend, background=background)
        written.append(save_image(out_dir / f"{stem}_{i:02d}.png", out.rgb))
        written.append(save_image(out_dir / f"{stem}_{i:02d}_depth.png",
                                  depth_to_image(out.depth, out.alpha)))
    return written


def cmd_demo(args: argparse.Namespace) -> int:
    from gush3r.io.ply import save_ply, save_splat
    from gush3r.procedural import orbit_camera, torus_scene

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = torus_scene(args.num, seed=args.seed)
    w, h = args.size
    cams = [orbit_camera(az, 28.0, 3.6, width=w, height=h)
            for az in torch.linspace(0.0, 360.0, args.views + 1)[:-1].tolist()]
    bg = torch.tensor([0.92, 0.94, 0.97])
    files = _render_views(scene, cams, out_dir, "view", args.backend, bg)
    files.append(save_ply(out_dir / "scene.ply", scene))
    files.append(save_splat(out_dir / "scene.splat", scene))
    dt = time.perf_counter() - t0
    print(f"gush3r demo: {scene.num} Gaussians, {len(cams)} views of {w}x{h} in {dt:.1f} s")
    for f in files:
        print(f"  {f}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from gush3r.io.image import depth_to_image, save_image
    from gush3r.io.ply import load_ply
    from gush3r.procedural import frame_scene
    from gush3r.render import rasterize

    scene = load_ply(args.ply)
    w, h = args.size
    cam = frame_scene(scene, args.azimuth, args.elevation, width=w, height=h, fov_x_deg=args.fov)
    t0 = time.perf_counter()
    with torch.no_grad():
        out = rasterize(scene, cam, backend=args.backend,
                        background=torch.tensor(args.background))
    dt = time.perf_counter() - t0
    out_path = Path(args.out) if args.out else Path(args.ply).with_suffix(".png")
    save_image(out_path, out.rgb)
    print(f"gush3r render: {scene.num} Gaussians -> {out_path} ({w}x{h}, {1e3 * dt:.0f} ms)")
    if args.depth:
        save_image(args.depth, depth_to_image(out.depth, out.alpha))
        print(f"  depth -> {args.depth}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from gush3r.io.ply import load_ply

    g = load_ply(args.ply)
    m = g.means
    print(f"{args.ply}: {g.num} Gaussians, SH degree {g.sh_degree}")
    if g.num:
        print(f"  bounds min {m.min(0).values.tolist()} max {m.max(0).values.tolist()}")
        print(f"  opacity mean {g.opacities.mean():.3f}, scale median "
              f"{g.scales.median():.4g} m")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from gush3r import __version__

    p = argparse.ArgumentParser(prog="gush3r", description=__doc__.split("\n\n")[0])
    p.add_argument("--version", action="version", version=f"gush3r {__version__}")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (torch.set_num_threads)")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="render a procedural scene to PNG and save it as PLY")
    d.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    d.add_argument("--num", type=int, default=60_000, help="number of Gaussians")
    d.add_argument("--views", type=int, default=4, help="number of views around the scene")
    d.add_argument("--size", type=_size, default=(640, 480), help="image size WxH")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--backend", default="auto", choices=["auto", "cpu", "gsplat", "reference"])
    d.set_defaults(fn=cmd_demo)

    r = sub.add_parser("render", help="render a 3DGS PLY file to PNG")
    r.add_argument("ply", help="INRIA-layout 3DGS .ply file")
    r.add_argument("-o", "--out", help="output PNG (default: next to the PLY)")
    r.add_argument("--depth", help="also write a depth visualisation to this PNG")
    r.add_argument("--size", type=_size, default=(800, 600), help="image size WxH")
    r.add_argument("--azimuth", type=float, default=30.0, help="degrees around the scene")
    r.add_argument("--elevation", type=float, default=25.0, help="degrees above the horizon")
    r.add_argument("--fov", type=float, default=50.0, help="horizontal field of view, degrees")
    r.add_argument("--background", type=float, nargs=3, default=(1.0, 1.0, 1.0))
    r.add_argument("--backend", default="auto", choices=["auto", "cpu", "gsplat", "reference"])
    r.set_defaults(fn=cmd_render)

    i = sub.add_parser("info", help="describe a 3DGS PLY file")
    i.add_argument("ply")
    i.set_defaults(fn=cmd_info)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        return args.fn(args)
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as exc:
        print(f"gush3r {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gush3r {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
