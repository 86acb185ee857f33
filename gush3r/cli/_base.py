"""What every ``gush3r`` command shares: the Typer app, the error handling (one line naming the
problem, exit code 2; 130 when interrupted; any other error one line too, exit code 1, its
traceback in a log file the line names, or on the terminal with ``--debug``), the option
parsers and choices."""

from __future__ import annotations

import functools
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated

import torch
import typer

app = typer.Typer(
    name="gush3r",
    help="The gush3r command line: people and scenes from monocular video as 3D Gaussians.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
)

class Backend(str, Enum):
    auto = "auto"
    cpu = "cpu"
    gsplat = "gsplat"
    reference = "reference"


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"


def parse_size(text: str) -> tuple[int, int]:
    if isinstance(text, tuple):  # a default already parsed
        return text
    try:
        w, h = (int(x) for x in str(text).lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"size must look like 640x480, got {text!r}") from None
    if w < 1 or h < 1:
        raise typer.BadParameter(f"size must be positive, got {text!r}")
    return w, h


def parse_people(text: str) -> tuple[int, int]:
    """``"2"`` -> ``(2, 2)``, ``"1-4"`` -> ``(1, 4)``."""
    if isinstance(text, tuple):
        return text
    parts = str(text).replace(" ", "").split("-")
    try:
        lo, hi = (int(parts[0]), int(parts[-1])) if len(parts) in (1, 2) else (None, None)
    except ValueError:
        lo = hi = None
    if lo is None or hi is None or not 0 <= lo <= hi:
        raise typer.BadParameter(
            f"--people must be a count like 2 or a range like 1-4 (low <= high), got {text!r}"
        )
    return lo, hi


class LastRun:
    """The exit code of the command that ran in the current :func:`main` call, and whether
    ``--debug`` was given."""

    code: int | None = None
    debug: bool = False


def write_traceback(label: str, exc: BaseException) -> Path | None:
    """The traceback of ``exc`` in a new log file under ``~/.cache/gush3r/logs`` (or
    ``$GUSH3R_CACHE_DIR/logs``); its path, or None when it cannot be written."""
    import os
    import time
    import traceback

    from gush3r.cache import cache_root

    try:
        folder = cache_root() / "logs"
        folder.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = folder / f"{label.replace(' ', '-')}-{stamp}-{os.getpid()}.log"
        text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        path.write_text(f"gush3r {label} {' '.join(sys.argv[1:])}\n\n{text}", encoding="utf-8")
        return path
    except OSError:
        return None


def unexpected_error(label: str, exc: BaseException) -> str:
    """The one line for an error no check foresaw (the traceback goes to a log file)."""
    where = write_traceback(label, exc)
    kind = "out of memory" if isinstance(exc, MemoryError) else type(exc).__name__
    detail = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    log = (f"the traceback is in {where}" if where is not None
           else "the traceback could not be written to a log file")
    return (f"gush3r {label}: unexpected error: {kind}" + (f": {detail}" if detail else "")
            + f" ({log}; run with --debug to see it here; please report it)")


def cli_command(name: str, help: str, parent: typer.Typer | None = None, group: str = ""):
    """Register a command (on ``parent``, default the root) whose errors print ``gush3r
    [GROUP] NAME: error: ...`` and give code 2."""
    label = f"{group} {name}".strip()

    def register(fn):
        @functools.wraps(fn)
        def run(*args, **kwargs):
            try:
                code = int(fn(*args, **kwargs) or 0)
            except (ValueError, FileNotFoundError, RuntimeError, OSError) as exc:
                print(f"gush3r {label}: error: {exc}", file=sys.stderr)
                code = 2
            except KeyboardInterrupt:
                print(f"gush3r {label}: interrupted", file=sys.stderr)
                code = 130
            except (typer.Exit, typer.Abort, SystemExit):
                raise
            except Exception as exc:  # noqa: BLE001 - one line, the traceback in a log
                if LastRun.debug:
                    raise
                print(unexpected_error(label, exc), file=sys.stderr)
                code = 1
            LastRun.code = code
            if code:
                raise typer.Exit(code)
            return code

        (parent or app).command(name, help=help)(run)
        return fn

    return register



class BodyModelName(str, Enum):
    anny = "anny"
    smplx = "smplx"


class Device(str, Enum):
    cpu = "cpu"
    cuda = "cuda"


class Precision(str, Enum):
    fp32 = "fp32"
    bf16 = "bf16"


class CameraSource(str, Enum):
    """Where the stream's cameras come from (gush3r.stream.cameras.CAMERA_SOURCES)."""
    track = "track"
    prior = "prior"


CAMERAS_HELP = ("the stream's cameras: track (the camera tracker on the prior's depth) or "
                "prior (the prior's pose head)")


SizeOption = Annotated[str, typer.Option(parser=parse_size, metavar="WxH", help="image size WxH")]


def _version(value: bool) -> None:
    if value:
        from gush3r import __version__

        print(f"gush3r {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    threads: Annotated[int | None, typer.Option(
        "--threads", metavar="N", help="CPU threads (torch.set_num_threads)")] = None,
    version: Annotated[bool, typer.Option(
        "--version", callback=_version, is_eager=True, help="print the version and exit")] = False,
    debug: Annotated[bool, typer.Option(
        "--debug", help="show the traceback of an unexpected error (instead of a log file)")]
        = False,
) -> None:
    LastRun.debug = debug
    if threads:
        torch.set_num_threads(threads)




_PATHS = {"out", "data", "val", "decoders", "smplx", "src", "ply", "depth", "sdist", "init",
          "base", "folder", "path", "paths", "source", "screenshot", "screenshots", "dst"}


def _metavar(annotation, name: str) -> str:
    import enum
    import types
    import typing

    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        return _metavar(args[0], name) if args else "TEXT"
    if typing.get_origin(annotation) in (list, tuple):
        inner = _metavar(args[0], name) if args else "TEXT"
        return inner if typing.get_origin(annotation) is list else " ".join([inner] * len(args))
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        return "[" + "|".join(str(m.value) for m in annotation) + "]"
    if annotation is bool:
        return ""
    if annotation is int:
        return "N"
    if annotation is float:
        return "X"
    if name == "set_":
        return "NAME=VALUE"
    return "PATH" if name in _PATHS else "TEXT"


def tidy_metavars(command) -> None:
    """Give every parameter without a metavar a plain one (``N``, ``X``, ``PATH``, ``TEXT``,
    ``[a|b]`` for choices) instead of Typer's ``<int range>`` and ``<str>``."""
    for param in getattr(command, "params", []):
        desc = getattr(param, "type_descriptor", None)
        if param.param_type_name == "argument":
            param.display_type_rich = lambda ctx: None  # the metavar says it
        if param.metavar is not None or desc is None:
            continue
        mv = _metavar(desc.annotation, param.name)
        if not mv:
            continue
        if param.param_type_name == "argument":
            if mv in ("PATH", "TEXT"):
                mv = param.name.upper()
        param.metavar = mv
    for sub in getattr(command, "commands", {}).values():
        tidy_metavars(sub)
