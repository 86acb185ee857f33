"""`gush3r reconstruct`: a video to Gaussians (over `gush3r.app.reconstruct`)."""

from __future__ import annotations

from typing import Annotated

import typer

from gush3r.cli._base import (
    CAMERAS_HELP,
    BodyModelName,
    CameraSource,
    Device,
    Precision,
    cli_command,
)


@cli_command("reconstruct", help="reconstruct a video (any FFmpeg format), an image folder or "
                                 "a glob ('frames/*.png') as Gaussians: scene.ply, people, "
                                 "cameras (OpenCV and nerfstudio), render_input.mp4, "
                                 "orbit.mp4 and summary.json in --out")
def reconstruct(
    source: Annotated[str | None, typer.Argument(
        metavar="INPUT", help="video file, image folder, image or quoted glob (with --resume: "
                              "optional)")] = None,
    out: Annotated[str, typer.Option(
        help="the result folder: new or empty (a previous result: with --overwrite or "
             "--resume)")] = "recon_out",
    model: Annotated[str, typer.Option(
        help="tiny (shipped, trained on synthetic data), a preset (672S, 672B, 672L, 896L: "
             "random weights) or a Human3R checkpoint (.pth / .safetensors)")] = "tiny",
    decoders: Annotated[str | None, typer.Option(
        help="a decoders .safetensors file (gush3r train export); default: the shipped "
             "ones for tiny")] = None,
    body: Annotated[BodyModelName, typer.Option(
        help="the body model: anny (tiny's, free) or smplx (the released Human3R's, needs "
             "--smplx)")] = BodyModelName.anny,
    smplx: Annotated[str | None, typer.Option(
        metavar="PATH", help="SMPLX_NEUTRAL.npz for --body smplx")] = None,
    device: Annotated[Device, typer.Option(help="cpu or cuda")] = Device.cpu,
    size: Annotated[int, typer.Option(
        min=32, max=4096, metavar="PX", help="the network image's long side")] = 256,
    every: Annotated[int, typer.Option(
        min=1, metavar="K", help="reconstruct every K-th frame")] = 1,
    max_frames: Annotated[int | None, typer.Option(
        min=1, metavar="N", help="stop after N reconstructed frames")] = None,
    posed_ply: Annotated[bool, typer.Option(
        help="also write every frame's posed people as PLY (humans/posed/)")] = False,
    images: Annotated[bool, typer.Option(
        help="save the frames the network saw (images/, for transforms.json)")] = True,
    videos: Annotated[bool, typer.Option(
        help="write render_input.mp4 and orbit.mp4")] = True,
    save_every: Annotated[int, typer.Option(
        min=1, metavar="N", help="save every N frames (what an interrupted run keeps)")] = 25,
    precision: Annotated[Precision, typer.Option(
        help="fp32, or bf16: bfloat16 matrix products in the prior and decoders (2.6x faster "
             "for 672S on CPUs with AMX; no faster for tiny)")] = Precision.fp32,
    orbit_frames: Annotated[int, typer.Option(
        min=0, metavar="N", help="frames of orbit.mp4 (0: as many as reconstructed, at "
                                 "least 24)")] = 0,
    video_size: Annotated[int, typer.Option(
        min=16, max=4320, metavar="PX",
        help="the videos' short side at most (the source's size up to this, never "
             "upscaled; rendered at that size)")] = 1080,
    drop_unconfirmed: Annotated[int, typer.Option(
        min=0, metavar="K", help="drop a scene voxel no later frame confirmed within K frames "
                                 "(bounds the map when the prior is inconsistent; 0: keep "
                                 "all)")] = 10,
    max_scene_gaussians: Annotated[int, typer.Option(
        min=0, metavar="N", help="the most Gaussians the scene map holds (the lowest-weight "
                                 "tenth goes beyond; 0: no cap)")] = 3_000_000,
    refine: Annotated[float, typer.Option(
        min=0, metavar="SECONDS",
        help="then refine the result on its frames for this long (scene, people; "
             "0: none): sharper, costs the time given (docs/refine.md)")] = 0.0,
    refine_cameras: Annotated[bool, typer.Option(
        help="the refinement also corrects each frame's camera and people's "
             "translations")] = False,
    refine_size: Annotated[int, typer.Option(
        min=0, metavar="PX", help="the refinement works on frames with this long side at "
                                  "most (0: the network image's size); the videos keep "
                                  "--video-size")] = 512,
    cameras: Annotated[CameraSource, typer.Option(help=CAMERAS_HELP)] = CameraSource.track,
    confirm: Annotated[str | None, typer.Option(
        metavar="N/M", help="a detected person becomes a track once seen in N of their first "
                            "M frames (1/1: at once; default 2/4, chosen on validation)")] = None,
    overwrite: Annotated[bool, typer.Option(
        help="replace the previous result in --out (only gush3r's files; it stays whole "
             "until the first save)")] = False,
    resume: Annotated[bool, typer.Option(
        help="continue the interrupted run in --out from its last saved frame, with its "
             "recorded settings (--device, --precision, --videos, --images, --posed-ply, "
             "--orbit-frames and --video-size may change)")] = False,
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
) -> int:
    from dataclasses import asdict

    from gush3r.app import ReconstructConfig
    from gush3r.app import reconstruct as run

    given = ReconstructConfig(
        model=model, decoders=decoders, body=BodyModelName(body).value, smplx=smplx,
        device=Device(device).value, size=size, every=every, max_frames=max_frames,
        posed_ply=posed_ply, save_every=save_every, images=images, videos=videos,
        orbit_frames=orbit_frames, precision=Precision(precision).value,
        video_size=video_size, drop_unconfirmed=drop_unconfirmed,
        max_scene_gaussians=max_scene_gaussians, refine=refine,
        refine_cameras=refine_cameras, refine_size=refine_size,
        cameras=CameraSource(cameras).value, confirm=confirm)
    if resume:
        if overwrite:
            raise ValueError("give --resume (continue the run in --out) or --overwrite "
                             "(replace it), not both")
        # the options given on the command line (those that differ from the defaults)
        defaults = asdict(ReconstructConfig())
        changed = {k: v for k, v in asdict(given).items() if v != defaults[k]}
        run(source, out, resume=True, overrides=changed, progress=progress)
        return 0
    if source is None:
        raise ValueError("give the INPUT video, image folder or glob")
    run(source, out, given, overwrite=overwrite, progress=progress)
    return 0
