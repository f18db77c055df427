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


@cli.command()
@click.option("--host", default=None, help="Bind address [SVGF_HOST; default 127.0.0.1].")
@click.option("--port", type=int, default=None, help="TCP port [SVGF_PORT; default 8000].")
@click.option("--device", default=None, help="OpenCL device spec P:D or name substring [SVGF_DEVICE].")
@click.option("--max-sessions", type=int, default=None, help="Live sessions at most (429 above) "
              "[SVGF_MAX_SESSIONS; 16].")
@click.option("--session-ttl", type=float, default=None, help="Idle seconds before a session is evicted "
              "[SVGF_SESSION_TTL; 300].")
@click.option("--max-body-mb", type=float, default=None, help="Largest request body in MiB (413 above) "
              "[SVGF_MAX_BODY_BYTES in bytes; 128 MiB].")
@click.option("--max-width", type=int, default=None, help="Largest frame width [SVGF_MAX_WIDTH; 4096].")
@click.option("--max-height", type=int, default=None, help="Largest frame height [SVGF_MAX_HEIGHT; 4096].")
@click.option("--workers", type=int, default=None, help="Worker threads for decode/denoise/encode "
              "[SVGF_WORKERS; 4].")
@click.option("--settings", "settings_json", default=None, help="Default DenoiserSettings as JSON, or "
              "@file.json [SVGF_SETTINGS].")
@click.option("--warmup/--no-warmup", default=None, help="Compile kernels at start-up [SVGF_WARMUP; on].")
@click.option("--log-level", default=None, help="uvicorn log level [SVGF_LOG_LEVEL; info].")
@click.option("--access-log/--no-access-log", default=True, show_default=True, help="Log every request.")
def serve(host, port, device, max_sessions, session_ttl, max_body_mb, max_width, max_height, workers,
          settings_json, warmup, log_level, access_log) -> None:
    """Run the HTTP denoise service (FastAPI + uvicorn; API under /v1, docs at /docs).

    Flags override SVGF_* environment variables. The bearer token is read from SVGF_API_TOKEN only
    (never a flag: it would show in ps).
    """
    import json
    from pathlib import Path

    from server.config import ServerConfig
    from server.serve import run

    settings = None
    if settings_json:
        text = Path(settings_json[1:]).read_text() if settings_json.startswith("@") else settings_json
        try:
            settings = json.loads(text)
        except ValueError as exc:
            raise click.BadParameter(f"not JSON: {exc}", param_hint="--settings") from exc
    try:
        config = ServerConfig.from_env(
            host=host, port=port, device=device, max_sessions=max_sessions, session_ttl_s=session_ttl,
            max_body_bytes=None if max_body_mb is None else int(max_body_mb * 2**20), max_width=max_width,
            max_height=max_height, workers=workers, settings=settings, warmup=warmup, log_level=log_level)
        run(config, access_log=access_log)
    except (ValueError, RuntimeError) as exc:
        raise InputError(str(exc)) from exc


def main() -> None:
    try:
        cli.main(standalone_mode=True)
    except KeyboardInterrupt:  # pragma: no cover
        sys.exit(130)


if __name__ == "__main__":
    main()
