"""`svgf`: the command-line front. Parses arguments and calls the packages; no logic of its own.

Exit codes: 0 ok, 1 usage error, 2 input error.
"""

from __future__ import annotations

import logging
import sys

import click


class InputError(click.ClickException):
    """Bad input (missing/unreadable file, wrong resolution...): exit code 2."""

    exit_code = 2


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", is_flag=True, help="Log at INFO level (device choice, channel mapping...).")
def cli(verbose: bool) -> None:
    """SVGF denoiser for 1-spp path-traced sequences (OpenCL)."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(name)s: %(message)s")


@cli.command()
def devices() -> None:
    """List every OpenCL platform/device and the one that would be selected."""
    import os

    from denoiser.device import choose, list_devices

    rows = list_devices()
    if not rows:
        from denoiser.device import INSTALL_HINT

        raise InputError(INSTALL_HINT)
    for r in rows:
        click.echo(f"{r.spec:5s} {r.kind:5s} {r.platform} ({r.platform_version}) / {r.name} "
                   f"[{r.version}, {r.compute_units} CU, {r.global_mem_bytes / 2**30:.1f} GiB]")
    spec = os.environ.get("SVGF_DEVICE") or None
    try:
        sel = choose(rows, spec)
    except ValueError as exc:
        raise InputError(str(exc)) from exc
    how = f"SVGF_DEVICE={spec!r}" if spec else "default rule: GPU, else best CPU platform"
    click.echo(f"selected: {sel.spec} {sel.platform} / {sel.name} ({how})")


@cli.command()
@click.option("-o", "--output", default="demo", show_default=True, help="Output folder.")
@click.option("--device", default=None, help="Device spec (P:D or name substring); default SVGF_DEVICE/auto.")
@click.option("--frames", default=16, show_default=True, help="Frames in the sequence.")
@click.option("--size", default="320x180", show_default=True, help="WxH.")
def demo(output: str, device: str | None, frames: int, size: str) -> None:
    """Denoise a built-in sequence and write EXRs, PNG previews and a metrics table to OUTPUT."""
    from denoiser.demo import run_demo

    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError as exc:
        raise click.BadParameter(f"expected WxH like 320x180, got {size!r}", param_hint="--size") from exc
    run_demo(output, width=w, height=h, frames=frames, device=device, echo=click.echo)


def main() -> None:
    try:
        cli.main(standalone_mode=True)
    except KeyboardInterrupt:  # pragma: no cover
        sys.exit(130)


if __name__ == "__main__":
    main()
