"""``sonar-mast3r checkpoint ...``: convert and download MASt3R weights."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from sonar_mast3r.errors import ConfigError

_DEFAULT_DIR = Path("checkpoints")


def register(app: typer.Typer) -> None:
    """Add the ``checkpoint`` command group."""
    group = typer.Typer(
        help="MASt3R weights: convert the official .pth to .safetensors, or download it.",
        no_args_is_help=True,
    )

    @group.command("convert")
    def convert(
        src: Path = typer.Argument(..., help="Input checkpoint (.pth or .safetensors)."),
        dst: Path = typer.Argument(..., help="Output .safetensors file (written atomically)."),
        config: Path | None = typer.Option(
            None,
            "--config",
            help="JSON architecture config (constructor_kwargs + dpt_overrides) for a "
            "non-official model; default: the official ViT-L/512.",
        ),
    ) -> None:
        """Convert a MASt3R checkpoint to safetensors.

        Reads SRC safely (torch weights-only unpickling with an allow-list: no code in the file
        can run), checks every key and shape against the architecture, and writes DST with all
        state-dict names and the stored constructor string in its metadata.
        """
        from rich.console import Console

        from sonar_mast3r.models.mast3r.checkpoint import convert_checkpoint

        cfg = _read_config(config) if config is not None else None
        with Console(stderr=True).status(f"converting {src} ..."):
            ckpt = convert_checkpoint(src, dst, config=cfg)
        typer.echo(f"wrote {dst} ({len(ckpt.state_dict)} tensors from {src})")

    @group.command("fetch")
    def fetch(
        output: Path = typer.Option(
            None, "--output", "-o", help="Where to save the .pth (default: ./checkpoints/NAME)."
        ),
        accept_licence: bool = typer.Option(
            False, "--accept-licence", "--yes", help="Accept the CC BY-NC-SA 4.0 weight licence."
        ),
        url: str = typer.Option(None, "--url", help="Download address (default: official)."),
        timeout: float = typer.Option(30.0, help="Network timeout in seconds."),
        safetensors: bool = typer.Option(
            False, "--safetensors", help="Also write a converted .safetensors next to it."
        ),
    ) -> None:
        """Download the official MASt3R ViT-L/512 metric weights (about 2.6 GB).

        Shows the non-commercial licence of the weights first and asks to accept it (or pass
        --accept-licence). Checks the downloaded file's keys and shapes, then writes OUTPUT
        atomically (a file that fails the check is not kept). Fails with a clear message when
        the machine is offline.
        """
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            DownloadColumn,
            Progress,
            TimeRemainingColumn,
            TransferSpeedColumn,
        )

        from sonar_mast3r.models.mast3r.checkpoint import convert_checkpoint
        from sonar_mast3r.models.mast3r.fetch import (
            CHECKPOINT_NAME,
            LICENCE_TEXT,
            OFFICIAL_URL,
            download_checkpoint,
        )

        if not timeout > 0:
            raise ConfigError(f"--timeout must be a positive number of seconds, got {timeout}")
        err = Console(stderr=True)
        err.print(LICENCE_TEXT, highlight=False, soft_wrap=True)
        if not accept_licence:
            if not sys.stdin.isatty():
                raise ConfigError("the weight licence was not accepted; pass --accept-licence")
            if not typer.confirm("Accept the licence and download?", default=False):
                raise ConfigError("the weight licence was not accepted; nothing downloaded")
        dest = output or _DEFAULT_DIR / CHECKPOINT_NAME
        src = url or OFFICIAL_URL
        verified: list[int] = []
        with Progress(
            "[progress.description]{task.description}",
            BarColumn(),
            DownloadColumn(),
            TransferSpeedColumn(),
            TimeRemainingColumn(),
            console=err,
        ) as bar:
            task = bar.add_task(f"downloading {dest.name}", total=None)
            download_checkpoint(
                dest,
                src,
                timeout=timeout,
                progress=lambda done, total: bar.update(task, completed=done, total=total),
                verify=lambda tmp: verified.append(_verify(tmp, str(dest))),
            )
        typer.echo(f"saved {dest} ({verified[0]} tensors, keys and shapes verified)")
        if safetensors:
            st = dest.with_suffix(".safetensors")
            convert_checkpoint(dest, st)
            typer.echo(f"wrote {st}")

    app.add_typer(group, name="checkpoint")


def _verify(path: Path, name: str) -> int:
    """Safe to unpickle, the official keys and shapes (before the file is put in place);
    returns the tensor count."""
    import torch

    from sonar_mast3r.models.mast3r.checkpoint import check_state_dict, read_checkpoint
    from sonar_mast3r.models.mast3r.model import Mast3rNet, resolve_config

    ckpt = read_checkpoint(path)
    with torch.device("meta"):
        net = Mast3rNet(resolve_config(None, ckpt.constructor))
    check_state_dict(net, ckpt.state_dict, name)
    return len(ckpt.state_dict)


def _read_config(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the JSON config ({exc})") from None
