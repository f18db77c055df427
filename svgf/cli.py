"""`svgf`: the command-line front. Parses arguments and calls the packages; no logic of its own.

Exit codes: 0 ok, 1 usage error, 2 input error.
"""

from __future__ import annotations

import logging
import sys

try:
    import click
except ModuleNotFoundError as _exc:  # the core install is the library alone; the command line is an extra
    if _exc.name != "click":
        raise
    raise SystemExit("svgf: the command line is not installed: pip install 'svgf-denoiser[cli]' "
                     "(or [tracer], [server], [all])") from None


class InputError(click.ClickException):
    """Bad input (missing/unreadable file, wrong resolution...): exit code 2."""

    exit_code = 2


def _split_field(message: str) -> tuple[str | None, str]:
    """``"frames: '5-1' is an empty range"`` -> ("frames", "'5-1' is an empty range"); (None, message) when
    it does not start with an argument name."""
    field, sep, rest = message.partition(": ")
    return (field, rest) if sep and field.isidentifier() else (None, message)


def _flagged(exc: Exception, flags: dict[str, str]) -> str:
    """A job's or the library's error message (it names the argument: ``frames: ...``) as this command's
    user knows it (``--frames: ...``)."""
    field, rest = _split_field(str(exc))
    return f"{flags[field]}: {rest}" if field in flags else str(exc)


def _bad_parameter(exc: Exception, flag: str) -> click.BadParameter:
    return click.BadParameter(_split_field(str(exc))[1], param_hint=flag)


def _require(extra: str, *modules: str) -> None:
    """Stop the command (exit 1) naming the extra to install when a module it needs is missing."""
    import importlib.util

    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        what = click.get_current_context().command_path
        raise click.ClickException(f"{what} needs {', '.join(missing)}, which the core install leaves out: "
                                   f"pip install 'svgf-denoiser[{extra}]'")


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
@click.option("--frames", default=16, show_default=True, help="Frames in the sequence (more than 4).")
@click.option("--size", default="320x180", show_default=True, help="WxH.")
@click.option("--scene", default="cornell-moving", show_default=True, help="Built-in scene (svgf render --list).")
@click.option("--reference-spp", type=int, default=64, show_default=True, help="Samples per pixel of the references.")
def demo(output: str, device: str | None, frames: int, size: str, scene: str, reference_spp: int) -> None:
    """Path-trace a built-in scene (1 spp + references), denoise it, write EXRs, PNGs, a sheet and metrics."""
    _require("cli,tracer", "PIL", "flip_evaluator")
    from svgf.jobs.args import parse_size
    from svgf.jobs.demo import run_demo
    from tracer import scenes

    try:
        w, h = parse_size(size)
    except ValueError as exc:
        raise _bad_parameter(exc, "--size") from exc
    if scene not in scenes.names():
        raise click.BadParameter(f"unknown scene {scene!r}; have: {', '.join(scenes.names())}", param_hint="--scene")
    if frames <= 4 or reference_spp < 1:
        raise click.BadParameter("--frames must be > 4 (warm-up) and --reference-spp >= 1")
    try:
        run_demo(output, width=w, height=h, frames=frames, device=device, scene=scene, reference_spp=reference_spp,
                 echo=click.echo)
    except RuntimeError as exc:  # no OpenCL platform, device build failure
        raise InputError(str(exc)) from exc


# --- --cluster on denoise / render / datasets build (units and runner in cluster/) -----------------
_CLUSTER_FLAGS = {"c_chunk": "--chunk", "c_warmup": "--warmup", "c_retries": "--retries",
                  "c_cpus": "--cpus-per-unit", "c_gpus": "--gpus-per-unit"}


def _cluster_options(warmup: bool):
    """--cluster and the flags of its units (values in the command's **kw as c_*)."""

    def deco(f):
        opts = [click.option("--cluster", "c_cluster", default=None, metavar="local|auto|ray://HOST:PORT",
                             help="Run as units (cluster/): local: this process, one after the other; auto: the "
                             "running Ray cluster (ray start --head, RAY_ADDRESS); ray://HOST:PORT: through the Ray "
                             "client. Every path must be the same on every node."),
                click.option("--chunk", "c_chunk", type=int, default=None, metavar="N",
                             help="With --cluster: frames a unit " + ("denoises [the whole shot, or to its next "
                                                                      "--reset-at cut]." if warmup else
                                                                      "traces [8].")),
                click.option("--retries", "c_retries", type=int, default=None, metavar="N",
                             help="With --cluster: tries again after a worker died or an I/O error [2]."),
                click.option("--cpus-per-unit", "c_cpus", type=float, default=None,
                             help="With --cluster: CPUs a unit asks for (its OpenCL threads on a CPU node) [1]."),
                click.option("--gpus-per-unit", "c_gpus", type=float, default=None,
                             help="With --cluster: GPUs a unit asks for (fractions share one) [0].")]
        if warmup:
            opts.insert(2, click.option("--warmup", "c_warmup", default=None, metavar="N|all",
                                        help="With --cluster --chunk: frames before a chunk denoised but not "
                                        "written (never across a cut); all: from the shot's start, exact [0]."))
        for o in reversed(opts):
            f = o(f)
        return f

    return deco


def _cluster_args(kw: dict) -> dict | None:
    """The --cluster flags of a command (None without --cluster; a usage error for a unit flag without it)."""
    given = {k: kw.pop(k, None) for k in ("c_cluster", *_CLUSTER_FLAGS)}
    if given["c_cluster"] is None:
        extra = [_CLUSTER_FLAGS[k] for k in _CLUSTER_FLAGS if given[k] is not None]
        if extra:
            raise click.UsageError(f"{', '.join(extra)}: only with --cluster")
        return None
    if given["c_cluster"] != "local":
        _require("cluster", "ray")
    from cluster.plan import PlanError, parse_warmup

    try:
        warmup = parse_warmup(given["c_warmup"])
    except PlanError as exc:
        raise _bad_parameter(exc, "--warmup") from exc
    if given["c_chunk"] is not None and given["c_chunk"] < 1:
        raise click.BadParameter(f"expected a number of frames >= 1, got {given['c_chunk']}", param_hint="--chunk")
    if given["c_warmup"] is not None and given["c_chunk"] is None:
        raise click.UsageError("--warmup: only with --chunk (a unit without chunks starts at the shot's start)")
    return {"cluster": given["c_cluster"], "chunk": given["c_chunk"], "warmup": warmup,
            "retries": 2 if given["c_retries"] is None else given["c_retries"],
            "cpus_per_unit": 1 if given["c_cpus"] is None else given["c_cpus"],
            "gpus_per_unit": 0 if given["c_gpus"] is None else given["c_gpus"]}


def _run_units(p, cl: dict, quiet: bool, **kw):
    """Run plan `p`'s units with the --cluster flags `cl`; the summary (errors as batch reports them)."""
    from cluster.runner import BatchError, run_batch

    try:
        return run_batch(p, cl["cluster"], retries=cl["retries"], cpus_per_unit=cl["cpus_per_unit"],
                         gpus_per_unit=cl["gpus_per_unit"], progress=not quiet and sys.stderr.isatty(), **kw)
    except ValueError as exc:
        raise click.UsageError(_flagged(exc, {"retries": "--retries", "cpus_per_unit": "--cpus-per-unit",
                                              "gpus_per_unit": "--gpus-per-unit"})) from exc
    except BatchError as exc:
        click.echo(exc.summary.line(), err=True)
        raise InputError(str(exc)) from exc
    except RuntimeError as exc:  # no Ray cluster there, no OpenCL device
        raise InputError(str(exc)) from exc


# --- datasets (logic in datasets_gen) -------------------------------------------------------------
@cli.group()
def datasets() -> None:
    """Named, deterministic benchmark sequences (noisy 1 spp + references, canonical EXRs + manifest.json)."""


@datasets.command("list")
@click.option("--root", default=None, help="Datasets folder [SVGF_DATASETS; ./datasets].")
def datasets_list(root: str | None) -> None:
    """List the named datasets and how much of each is built under ROOT."""
    from datasets_gen import dataset_dir, get, load_manifest, names

    for name in names():
        d = get(name)
        m = load_manifest(name, root)
        if m is None:
            state = "not built"
        else:
            done = sum(s.get("frames_done", 0) for s in m["sequences"])
            total = len(m["frames"]) * len(m["sequences"])
            state = "built" if done == total else f"partial: {done}/{total} frames"
            state += f" ({dataset_dir(name, root)})"
        click.echo(f"{name:12s} {d.summary()}  [{state}]")
        click.echo(f"{'':12s} {d.description}")


def _dataset_renderer(cl: dict, device: str | None, quiet: bool):
    """`datasets_gen.build`'s render_elsewhere for --cluster: the missing frames as render units."""
    from cluster.datasets import collect, dataset_units
    from cluster.plan import Plan, PlanError
    from cluster.unit import run_render_unit

    def render(jobs: list[dict]) -> dict:
        try:
            units = dataset_units(jobs, chunk=cl["chunk"])
        except PlanError as exc:
            raise click.UsageError(_flagged(exc, {"chunk": "--chunk"})) from exc
        summary = _run_units(Plan(units, [], frames_total=sum(len(j["frames"]) for j in jobs)), cl, quiet,
                             device=device, unit_fn=run_render_unit)
        if not quiet:
            click.echo(f"{summary.frames_written} frames traced (noisy + reference) in {summary.done} units on "
                       f"{len(summary.processes)} processes, {len(summary.nodes)} nodes ({summary.mode}, "
                       f"{summary.retries} retries) in {summary.wall_s:.2f} s")
        return collect(units, summary.results)

    return render


@datasets.command("build")
@click.argument("name")
@click.option("--root", default=None, help="Datasets folder [SVGF_DATASETS; ./datasets].")
@click.option("--scenes", default=None, metavar="LIST", help="Only these of the dataset's scenes (comma-separated).")
@click.option("--device", default=None, help="Device spec (P:D or name substring); default SVGF_DEVICE/auto.")
@click.option("-q", "--quiet", is_flag=True, help="No progress or summary.")
@_cluster_options(warmup=False)
def datasets_build(name: str, root: str | None, scenes: str | None, device: str | None, quiet: bool, **kw) -> None:
    """Render dataset NAME (what is missing: building again skips finished frames) and write its manifest."""
    _require("tracer", "tqdm")
    from datasets_gen import build as build_dataset
    from datasets_gen import dataset_dir, get, names

    if name not in names():
        raise click.BadParameter(f"unknown dataset {name!r}; have: {', '.join(names())}", param_hint="NAME")
    cl = _cluster_args(kw)
    elsewhere = None
    if cl is not None:
        if get(name).renderer != "tracer":
            raise click.UsageError(f"--cluster: dataset {name} is rendered by {get(name).renderer}, not the path "
                                   "tracer; only tracer datasets build on a cluster (build it without --cluster)")
        elsewhere = _dataset_renderer(cl, device, quiet)
    try:
        m = build_dataset(name, root=root, device=device, scenes=scenes.split(",") if scenes else None,
                          progress=False if quiet else None, echo=None if quiet else click.echo,
                          render_elsewhere=elsewhere)
    except KeyError as exc:
        raise click.BadParameter(str(exc.args[0]), param_hint="--scenes") from exc
    except RuntimeError as exc:
        raise InputError(str(exc)) from exc
    if not quiet:
        for s in m["sequences"]:
            click.echo(f"{s['scene']:16s} {s['frames_done']}/{len(m['frames'])} frames, reference {s['reference_spp']} "
                       f"spp, mean motion {s['mean_motion_px'] or 0:.2f} px/frame, render "
                       f"{s['render_seconds']['noisy'] + s['render_seconds']['reference']:.0f} s")
        click.echo(f"manifest: {dataset_dir(name, root) / 'manifest.json'}")


@cli.command()
@click.option("--host", default=None, help="Bind address [SVGF_HOST; default 127.0.0.1].")
@click.option("--port", type=int, default=None, help="TCP port [SVGF_PORT; default 8000].")
@click.option("--device", default=None, help="OpenCL device spec P:D or name substring [SVGF_DEVICE].")
@click.option("--max-sessions", type=int, default=None, help="Live sessions at most (429 above) "
              "[SVGF_MAX_SESSIONS; 16].")
@click.option("--session-ttl", type=float, default=None, help="Idle seconds before a session is evicted "
              "[SVGF_SESSION_TTL; 300].")
@click.option("--max-body-mb", type=float, default=None, help="Largest request body in MiB (413 above) "
              "[SVGF_MAX_BODY_BYTES in bytes; 256 MiB: a 1920x1080 uncompressed float frame].")
@click.option("--max-width", type=int, default=None, help="Largest frame width [SVGF_MAX_WIDTH; 4096].")
@click.option("--max-height", type=int, default=None, help="Largest frame height [SVGF_MAX_HEIGHT; 4096].")
@click.option("--workers", type=int, default=None, help="Worker threads for decode/denoise/encode "
              "[SVGF_WORKERS; 4].")
@click.option("--settings", "settings_json", default=None, help="Default DenoiserSettings as JSON, or "
              "@file.json [SVGF_SETTINGS].")
@click.option("--warmup/--no-warmup", default=None, help="Compile kernels at start-up [SVGF_WARMUP; on].")
@click.option("--output-compression", default=None, help="EXR compression of responses unless a request "
              "asks (?compression=) [SVGF_OUTPUT_COMPRESSION; zip]: zip, none, rle, zips, piz, dwaa.")
@click.option("--isolate/--no-isolate", default=None, help="OpenCL work in a supervised worker process: a "
              "native crash or stuck kernel costs the sessions their history (503 + Retry-After), not the "
              "server [SVGF_ISOLATE; on].")
@click.option("--frame-deadline", type=float, default=None, help="Seconds a frame may take in the worker "
              "before it is killed as stuck and restarted [SVGF_FRAME_DEADLINE; 60].")
@click.option("--cluster", default=None, help="Sessions as actors on this Ray cluster: auto, local, "
              "ray://HOST:PORT [SVGF_CLUSTER; unset: in this process]. Needs the [cluster] extra.")
@click.option("--cpus-per-session", type=float, default=None, help="With --cluster: CPUs per session's actor "
              "[SVGF_CLUSTER_CPUS; 1].")
@click.option("--gpus-per-session", type=float, default=None, help="With --cluster: GPUs per session's actor, "
              "fractions share one [SVGF_CLUSTER_GPUS; 0].")
@click.option("--replay-frames", type=int, default=None, help="With --cluster: frames kept per session to "
              "rebuild a restarted actor's history [SVGF_REPLAY_FRAMES; 8].")
@click.option("--log-level", default=None, help="uvicorn log level [SVGF_LOG_LEVEL; info].")
@click.option("--access-log/--no-access-log", default=True, show_default=True, help="Log every request.")
def serve(host, port, device, max_sessions, session_ttl, max_body_mb, max_width, max_height, workers,
          settings_json, warmup, output_compression, isolate, frame_deadline, cluster, cpus_per_session,
          gpus_per_session, replay_frames, log_level, access_log) -> None:
    """Run the HTTP denoise service (FastAPI + uvicorn; API under /v1, docs at /docs).

    Flags override SVGF_* environment variables; every other limit (timeouts, body sizes, ordering,
    concurrency) is an SVGF_* variable listed in the README. The bearer token is read from
    SVGF_API_TOKEN only (never a flag: it would show in ps).
    """
    _require("server", "fastapi", "uvicorn")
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
            max_height=max_height, workers=workers, settings=settings, warmup=warmup,
            output_compression=output_compression, isolate=isolate, frame_deadline_s=frame_deadline,
            cluster=cluster, cpus_per_session=cpus_per_session, gpus_per_session=gpus_per_session,
            replay_frames=replay_frames, log_level=log_level)
    except ValueError as exc:  # a bad flag or SVGF_* value: usage error (exit 1)
        raise click.UsageError(str(exc)) from exc
    try:
        run(config, access_log=access_log)
    except (ValueError, RuntimeError) as exc:  # no such device, no OpenCL: input error (exit 2)
        raise InputError(str(exc)) from exc


# --- denoise / compare (EXR sequences; logic in svgf.jobs.denoise and svgf.jobs.compare) ---------
_AOV_FIELDS = ("color", "albedo", "normal", "depth", "position", "object_id", "motion", "emission")
_COMPRESSIONS = ("none", "zip", "zips", "piz", "rle", "dwaa")  # denoiser.io.canonical.COMPRESSIONS
# what a job's error names (``frames: ...``) -> the flag of each command
_DENOISE_FLAGS = {"frames": "--frames", "aovs": "--aov", "compression": "--compression", "preview": "--preview",
                  "reset_at": "--reset-at", "io_threads": "--io-threads", "output_mode": "--output-mode",
                  "layers": "--layers", "ocio_config": "--ocio-config", "view": "--view"}
_COMPARE_FLAGS = {"frames": "--frames", "skip": "--skip", "sheet_frames": "--sheet-frames"}
_RENDER_FLAGS = {"frames": "--frames", "output": "-o", "reference_out": "--reference-out",
                 "reference_spp": "--reference-spp"}


def _settings_options(f):
    """One flag per DenoiserSettings field (``--sigma-luminance 8``, ``--no-temporal``...)."""
    from denoiser.settings import DenoiserSettings

    for name, default, rng, doc in reversed(DenoiserSettings.describe_fields()):
        flag = name.replace("_", "-")
        if isinstance(default, bool):
            f = click.option(f"--{flag}/--no-{flag}", f"s_{name}", default=None,
                             help=f"{doc} [default: {'on' if default else 'off'}]")(f)
        else:
            typ = int if isinstance(default, int) else float
            f = click.option(f"--{flag}", f"s_{name}", type=typ, default=None, metavar=typ.__name__.upper(),
                             help=f"{doc} [{rng[0]}; {rng[1]}], default {default}.")(f)
    return f


def _settings_from(kw: dict):
    from denoiser.settings import DenoiserSettings

    given = {k[2:]: v for k, v in kw.items() if k.startswith("s_") and v is not None}
    try:
        return DenoiserSettings(**given)
    except ValueError as exc:
        raise click.UsageError(f"denoiser settings: {exc}") from exc


_MAX_DECODED_MIB = 4096  # denoiser.io.header.MAX_DECODED_BYTES


def _decode_budget(max_decoded_mb: float | None) -> tuple[int, tuple[str, str]]:
    """The decoded-size limit per input EXR in bytes (--max-decoded-mb, else SVGF_MAX_DECODED_BYTES, else
    the default), and for the error message where it came from and how to raise it."""
    import os

    from denoiser.io.header import MAX_DECODED_BYTES

    if max_decoded_mb is not None:
        if not max_decoded_mb > 0:
            raise click.BadParameter(f"expected a size in MiB > 0, got {max_decoded_mb:g}",
                                     param_hint="--max-decoded-mb")
        return int(max_decoded_mb * 2**20), ("--max-decoded-mb", "raise --max-decoded-mb if the file is right")
    env = os.environ.get("SVGF_MAX_DECODED_BYTES", "").strip()
    if env:
        try:
            value = int(float(env))
        except ValueError:
            value = 0
        if value <= 0:
            raise click.UsageError(f"SVGF_MAX_DECODED_BYTES: expected a size in bytes > 0, got {env!r}")
        return value, ("SVGF_MAX_DECODED_BYTES", "raise SVGF_MAX_DECODED_BYTES or pass --max-decoded-mb if "
                       "the file is right")
    return MAX_DECODED_BYTES, ("--max-decoded-mb default", "pass --max-decoded-mb (or set "
                               "SVGF_MAX_DECODED_BYTES) to raise it if the file is right")


def _aov_names() -> tuple[str, ...]:
    from denoiser.pipeline import AOVS

    return AOVS


def _aov_options(f):
    for name in reversed(_AOV_FIELDS):
        f = click.option(f"--{name.replace('_', '-')}", f"aov_{name}", default=None, metavar="PATTERN",
                         help=f"Read {name} from its own files (e.g. {name}_####.exr); overrides INPUT's.")(f)
    return f


def _denoise_units(cl, inputs, output, frames, mapping, reset_at, aov, use_float, compression, force, skip_missing,
                   budget, settings, device, reference, preset, quiet, output_mode=None, layers=None, preview=None,
                   ocio_config=None, view=None) -> None:
    """`svgf denoise --cluster`: the shot, planned and checked as without it, as units of cluster/. Plain
    rgb EXR output runs as batch units (`cluster.unit.run_unit`); Blender multilayer input, layer/replace
    outputs, image outputs and previews run the command's own job on each unit's frames
    (`cluster.unit.run_job_unit`)."""
    import functools
    import os

    from cluster.plan import PlanError, plan, shot_from_job
    from denoiser.io.header import MAX_DECODED_BYTES
    from svgf.jobs.denoise import plan_denoise

    # every node opens the files by path: absolute, as this process resolves them (a worker's working
    # folder is not this one's)
    inputs = {k: os.path.abspath(v) for k, v in inputs.items()}
    output = os.path.join(os.path.abspath(output), "") if output.endswith(("/", os.sep)) else os.path.abspath(output)
    # existing outputs are finished frames (written atomically): skipped unless --force, so a run resumes
    args = dict(inputs=dict(inputs), output=output, aovs=aov, half=not use_float, compression=compression,
                mapping=list(mapping) or None, reset_at=reset_at, skip_missing=skip_missing,
                max_decoded_bytes=budget, output_mode=output_mode, layers=layers, preview=preview,
                ocio_config=ocio_config, view=view)
    job = plan_denoise(**args, frames=frames, force=True)
    whole_job = (any(t.blender for t in job.targets or ()) or job.output_mode != "rgb" or job.image_format is not None
                 or bool(job.previews or job.layer_outputs or job.layer_previews) or budget != MAX_DECODED_BYTES)
    if not quiet:
        for note in job.notes:
            click.echo(note, err=True)
    for p in job.skipped:
        click.echo(f"warning: {p}: missing, skipped", err=True)
    try:
        p = plan([shot_from_job(job, inputs, output)], chunk=cl["chunk"], warmup=cl["warmup"], force=force)
    except PlanError as exc:
        raise InputError(_flagged(exc, _DENOISE_FLAGS)) from exc
    if not p.units:
        if not quiet:
            click.echo(f"nothing to do: all {p.frames_total} outputs exist (--force writes them again)")
        return
    unit_fn = {}
    if whole_job:
        from cluster.unit import run_job_unit

        unit_fn = {"unit_fn": functools.partial(run_job_unit, job=args)}
    summary = _run_units(p, cl, quiet, settings=settings, device=device, reference=reference, preset=preset,
                         **unit_fn)
    if not quiet:
        click.echo(summary.line())


@cli.command()
@click.argument("input", required=False)
@click.option("-o", "--output", required=True, help="Output pattern (out/frame_####.exr), folder (input "
              "names kept) or, for one frame, file. .tif/.tiff: float32 linear TIFF; .hdr: Radiance RGBE; .png: "
              "16-bit through the preview look (rgb mode only; docs/outputs.md).")
@click.option("--frames", default=None, help="Frames to process: 1-100, 1-100x2 (or 1-100:2, every 2nd), "
              "1-10,20,30-40 [default: what is on disk; a gap is a missing frame].")
@_aov_options
@click.option("--map", "mapping", multiple=True, metavar="FIELD=CH[,CH..]", help="Override the detected "
              "channels, e.g. normal=N.X,N.Y,N.Z or motion=Vector.X,-Vector.Y or object_id=none or "
              "'albedo=Denoising Albedo.R,Denoising Albedo.G,Denoising Albedo.B' (Blender input uses DiffCol + "
              "GlossCol when present) (repeatable; layer=NAME picks a Blender view layer; docs/blender-input.md).")
@click.option("--device", default=None, help="OpenCL device spec P:D or name substring [SVGF_DEVICE; auto].")
@click.option("--reference", is_flag=True, help="Use the numpy reference denoiser (no OpenCL; slow).")
@click.option("--preset", type=click.Choice(["realtime", "quality"]), default="realtime", show_default=True,
              help="realtime: the OpenCL SVGF pipeline. quality: Intel OIDN per frame, then the OpenCL temporal "
              "stabiliser (needs pyoidn: the [quality] extra; about 10x the time of realtime).")
@click.option("--aov", default="", metavar="LIST", help=f"Extra output channels: {','.join(_aov_names())}.")
@click.option("--preview", type=click.Choice(["png"]), default=None,
              help="Also write a tonemapped PNG per frame.")
@click.option("--ocio-config", default=None, metavar="CONFIG.OCIO", help="Previews through this OCIO config "
              "[default: Blender input: Blender's config.ocio when installed; else Reinhard + sRGB].")
@click.option("--view", default=None, help="The OCIO view of the previews [default: AgX, else Filmic, else the "
              "config's default].")
@click.option("--reset-at", default=None, metavar="LIST",
              help="Drop the history at these frames (cuts): 1,50.")
@click.option("--output-mode", type=click.Choice(["replace", "layer", "rgb"]), default=None,
              help="replace: a copy of the source EXR with the colour (Blender Combined) denoised; layer: a copy "
              "that gains <layer>.Denoised.R/G/B (denoised.R/G/B for canonical input); rgb: the denoised R G B "
              "only. Copies keep every other channel, the metadata and both windows bit for bit "
              "(docs/outputs.md) [default: layer for Blender multilayer input, else rgb].")
@click.option("--layers", default=None, metavar="all|NAME[,NAME..]", help="Blender view layers to denoise, "
              "each with its own history [default: all that have the needed passes]. rgb mode with several: "
              "out/<layer>/<file>.")
@click.option("--float", "use_float", is_flag=True, help="Write the denoised colour as float32 [default: rgb "
              "half; layer/replace the type of the source's colour].")
@click.option("--compression", type=click.Choice(_COMPRESSIONS), default=None,
              help="EXR compression [default: rgb zip; layer/replace the source's, lossy ones (DWA, B44) zip].")
@click.option("--force", is_flag=True, help="Overwrite existing outputs (inputs are never overwritten).")
@click.option("--skip-missing", is_flag=True, help="Go on past missing frames (history resets after a gap).")
@click.option("--io-threads", default=1, show_default=True, help="Frames read ahead (and written behind) in "
              "parallel; each holds one frame in memory. Raise it when decoding is slower than denoising.")
@click.option("--max-decoded-mb", type=float, default=None, metavar="MIB", help="Refuse an input EXR whose "
              "channels would take more than this decoded (read from its header, before decoding) "
              f"[SVGF_MAX_DECODED_BYTES in bytes; {_MAX_DECODED_MIB} MiB].")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar, mapping line or summary.")
@_cluster_options(warmup=True)
@_settings_options
def denoise(input, output, frames, mapping, device, reference, preset, aov, preview, ocio_config, view, reset_at,
            output_mode, layers, use_float, compression, force, skip_missing, io_threads, max_decoded_mb, quiet,
            **kw) -> None:
    """Denoise an EXR sequence (canonical, Blender Cycles multilayer, or one file per AOV) to OUTPUT.

    INPUT: frame_####.exr (each # one digit of padding, as in Blender and Nuke; @ too), frame_%04d.exr,
    frame_$F4.exr (Houdini), a folder of one sequence, or one file. Streams: the next frame is read while the current
    one is denoised. Exit 2 on bad input (missing/truncated file, missing channel, resolution change,
    an output that cannot be written). Half outputs are clamped to ±65504 (a warning says how many values).
    """
    _require("cli", *(["tqdm"] if not quiet and sys.stderr.isatty() else []), *(["PIL"] if preview else []))
    if preset == "quality":
        _require("quality", "pyoidn")
        if reference:
            raise click.UsageError("--reference is the numpy twin of the realtime pipeline: not with --preset quality")
    import logging as _logging

    from denoiser.io.canonical import FrameFormatError
    from denoiser.io.header import DecodeBudgetError
    from denoiser.io.reader import reshade_block_for
    from svgf.jobs.denoise import make_denoiser_factory, plan_denoise, run_denoise
    from svgf.jobs.sequence import SequenceError

    budget, budget_hint = _decode_budget(max_decoded_mb)
    settings = _settings_from(kw)
    inputs = {f: kw[f"aov_{f}"] for f in _AOV_FIELDS if kw.get(f"aov_{f}")}
    if input:
        inputs = {"frame": input, **inputs}
    if not inputs:
        raise click.UsageError("give INPUT (frame_####.exr) or per-AOV patterns (--color ... --normal ...)")
    if not quiet:
        _logging.getLogger("svgf.io").setLevel(_logging.INFO)
    cl = _cluster_args(kw)
    if cl is not None:
        if io_threads != 1:
            raise click.UsageError("--io-threads: not with --cluster (each unit reads one frame ahead and writes "
                                   "one behind; more units in parallel use more cores)")
    try:
        if cl is not None:
            _denoise_units(cl, inputs, output, frames, mapping, reset_at, aov, use_float, compression, force,
                           skip_missing, budget, settings, device, reference, preset, quiet, output_mode=output_mode,
                           layers=layers, preview=preview, ocio_config=ocio_config, view=view)
            return
        job = plan_denoise(inputs, output, frames=frames, aovs=aov, preview=preview, half=not use_float,
                           compression=compression, mapping=list(mapping) or None, reset_at=reset_at,
                           force=force, skip_missing=skip_missing, max_decoded_bytes=budget,
                           output_mode=output_mode, layers=layers, ocio_config=ocio_config, view=view,
                           reshade_block=reshade_block_for(settings))
        for p in job.skipped:
            click.echo(f"warning: {p}: missing, skipped", err=True)
        if not quiet:
            for note in job.notes:
                click.echo(note, err=True)
        make = make_denoiser_factory(settings, device=device, reference=reference, preset=preset)
        summary = run_denoise(job, make, progress=not quiet and sys.stderr.isatty(), io_threads=io_threads)
    except DecodeBudgetError as exc:
        raise InputError(f"{exc.explain(budget_hint[0])}; {budget_hint[1]}") from exc
    except (FrameFormatError, SequenceError) as exc:
        raise InputError(_flagged(exc, _DENOISE_FLAGS)) from exc
    except RuntimeError as exc:  # no OpenCL platform, device build failure
        raise InputError(str(exc)) from exc
    except OSError as exc:  # a file that cannot be read or written, named by the error
        raise InputError(f"{exc.filename or 'I/O'}: {exc.strerror or exc}") from exc
    if not quiet:
        click.echo(summary.line())


@cli.command()
@click.argument("test")
@click.argument("ref")
@click.option("--frames", default=None, help="Frames to compare: 1-100, 1-100x2, 1,5,9-12 [default: TEST on "
              "disk].")
@click.option("--skip", default=0, show_default=True, help="Warm-up frames left out of the means.")
@click.option("--noisy", default=None, metavar="PATTERN",
              help="Noisy input sequence (a column of the sheet).")
@click.option("--sheet", default=None, metavar="PNG", help="Write a contact sheet: noisy | denoised | "
              "reference, and under each frame a row of their FLIP heatmaps.")
@click.option("--plot", default=None, metavar="PNG", help="Write a chart of PSNR, FLIP and temporal error per "
              "frame (TEST, and NOISY when given).")
@click.option("--sheet-frames", default=None, metavar="LIST", help="Frames on the sheet [first after the "
              "warm-up, middle, last].")
@click.option("--json", "json_path", default=None, metavar="PATH",
              help="Write the results as JSON ('-' = stdout).")
@click.option("--fail-psnr", type=float, default=None, metavar="DB",
              help="Exit 2 if the mean PSNR is below this.")
@click.option("--exposure", type=float, default=1.0, show_default=True, help="Exposure before tonemapping.")
@click.option("--force", is_flag=True, help="Overwrite an existing --sheet / --json file.")
@click.option("-q", "--quiet", is_flag=True, help="Only the mean line (and errors).")
def compare(test, ref, frames, skip, noisy, sheet, plot, sheet_frames, json_path, fail_psnr, exposure, force,
            quiet) -> None:
    """Per-frame and mean PSNR, SSIM (tonemapped), FLIP (HDR), relMSE and temporal error of TEST vs REF.

    TEST and REF are sequences (frame_####.exr) or single files, matched by frame number.
    """
    _require("cli", "flip_evaluator", *(["PIL"] if sheet else []), *(["matplotlib"] if sheet or plot else []))
    from pathlib import Path

    from denoiser.io.canonical import FrameFormatError
    from svgf.jobs.args import parse_frames
    from svgf.jobs.compare import compare_sequences, table, to_json, write_json
    from svgf.jobs.sequence import SequenceError, check_outputs, resolve

    try:
        outs = [Path(p) for p in (sheet, plot, json_path) if p and p != "-"]
        if outs:
            pats = {"a": test, "b": ref, **({"c": noisy} if noisy else {})}
            items, _ = resolve(pats, parse_frames(frames), skip_missing=True)
            check_outputs(outs, [p for _, ps in items for p in ps.values()], force)
        result = compare_sequences(test, ref, frames=frames, skip=skip, noisy=noisy, sheet=sheet,
                                   sheet_frames=sheet_frames, exposure=exposure, plot=plot)
    except (FrameFormatError, SequenceError) as exc:
        raise InputError(_flagged(exc, _COMPARE_FLAGS)) from exc
    if json_path == "-":
        click.echo(to_json(result))
    else:
        if json_path:
            write_json(json_path, result)
        click.echo(table(result, per_frame=not quiet))
        if sheet and not quiet:
            click.echo(f"contact sheet: {sheet}")
        if plot and not quiet:
            click.echo(f"per-frame chart: {plot}")
    mean_psnr = result["mean"]["psnr"]
    if fail_psnr is not None and mean_psnr is not None and not (mean_psnr >= fail_psnr):
        raise InputError(f"mean PSNR {mean_psnr:.2f} dB is below --fail-psnr {fail_psnr:g}")


@cli.command()
@click.argument("scene", required=False)
@click.option("--list", "list_scenes", is_flag=True, help="List the built-in scenes and exit.")
@click.option("--frames", default="1-24", show_default=True, help="Frames: 1-24, 5, 1-10,20.")
@click.option("--spp", type=int, default=1, show_default=True, help="Samples per pixel of the noisy frames.")
@click.option("--size", default="640x360", show_default=True, help="WxH.")
@click.option("-o", "--output", default="out/frame_####.exr", show_default=True,
              help="Output pattern (#### or %04d = frame number); canonical EXR layout.")
@click.option("--reference-spp", type=int, default=None, help="Also render references with this many spp.")
@click.option("--reference-out", default=None, help="Reference output pattern (ref/frame_####.exr).")
@click.option("--depth", "max_depth", type=int, default=4, show_default=True,
              help="Bounces after the first hit.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed (same seed, same image).")
@click.option("--half", is_flag=True, help="Write colour and G-buffer as half floats.")
@click.option("--gbuffer", type=click.Choice(["centre", "sample"]), default="centre", show_default=True,
              help="G-buffer ray: through the pixel centre (noise-free), or through colour sample 0's jittered "
                   "point (1-sample AOVs, as Blender Cycles writes them).")
@click.option("--device", default=None, help="Device spec (P:D or name substring); default SVGF_DEVICE/auto.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar or summary.")
@_cluster_options(warmup=False)
def render(scene, list_scenes, frames, spp, size, output, reference_spp, reference_out, max_depth, seed, half,
           gbuffer, device, quiet, **kw) -> None:
    """Path-trace built-in SCENE (OpenCL, noisy + G-buffer + motion) to canonical EXRs."""
    _require("tracer", "tqdm")
    from svgf.jobs.args import parse_frames, parse_size
    from svgf.jobs.render import render_sequence
    from tracer import scenes

    if list_scenes:
        for name, desc in scenes.describe().items():
            click.echo(f"{name:16s} {desc}")
        return
    if not scene:
        raise click.UsageError("SCENE is required (svgf render --list shows them)")
    if scene not in scenes.names():
        raise click.BadParameter(f"unknown scene {scene!r}; have: {', '.join(scenes.names())}",
                                 param_hint="SCENE")
    try:
        frame_list = parse_frames(frames) or []
    except ValueError as exc:
        raise _bad_parameter(exc, "--frames") from exc
    try:
        w, h = parse_size(size)
    except ValueError as exc:
        raise _bad_parameter(exc, "--size") from exc
    if spp < 1 or (reference_spp is not None and reference_spp < 1):
        raise click.BadParameter("expected >= 1", param_hint="--spp/--reference-spp")
    if (reference_spp is None) != (reference_out is None):
        raise click.UsageError("--reference-spp and --reference-out go together")
    cl = _cluster_args(kw)
    if cl is not None:
        _render_units(cl, scene, frame_list, output, spp, (w, h), reference_spp, reference_out, seed, max_depth,
                      half, device, quiet, gbuffer)
        return
    try:
        written = render_sequence(scene, frame_list, output, spp=spp, size=(w, h),
                                  reference_spp=reference_spp, reference_out=reference_out, device=device,
                                  seed=seed, max_depth=max_depth, half=half, gbuffer=gbuffer,
                                  progress=None if not quiet else False,
                                  echo=None if quiet else click.echo)
    except ValueError as exc:
        raise click.UsageError(_flagged(exc, _RENDER_FLAGS)) from exc
    if not quiet:
        click.echo(f"wrote {len(written)} files ({written[0]} ... {written[-1]})")


def _render_units(cl, scene, frames, output, spp, size, reference_spp, reference_out, seed, max_depth, half, device,
                  quiet, gbuffer="centre") -> None:
    """`svgf render --cluster`: the frames as units of cluster/ (each traces its frames as svgf render does)."""
    from cluster.plan import Plan, PlanError, render_units
    from cluster.unit import run_render_unit

    try:
        units = render_units(scene, scene, frames, output, size=size, spp=spp, reference_spp=reference_spp,
                             reference_out=reference_out, seed=seed, max_depth=max_depth, half=half,
                             gbuffer=gbuffer, chunk=cl["chunk"])
    except PlanError as exc:
        raise click.UsageError(_flagged(exc, {**_RENDER_FLAGS, "chunk": "--chunk"})) from exc
    summary = _run_units(Plan(units, [], frames_total=len(frames)), cl, quiet, device=device, unit_fn=run_render_unit)
    if not quiet:
        files = [f for u in units for f in u.outputs]
        click.echo(f"wrote {len(files)} files ({files[0]} ... {files[-1]}) in {summary.done} units on "
                   f"{len(summary.processes)} processes, {len(summary.nodes)} nodes ({summary.mode}, "
                   f"{summary.retries} retries) in {summary.wall_s:.2f} s")


_BATCH_FLAGS = {"frames": "--frames", "reset_at": "--reset-at", "chunk": "--chunk", "warmup": "--warmup",
                "retries": "--retries", "cpus_per_unit": "--cpus-per-unit", "gpus_per_unit": "--gpus-per-unit"}


@cli.command()
@click.argument("manifest")
@click.option("-o", "--output", default=None, help="Output pattern when MANIFEST is one shot's input pattern.")
@click.option("--frames", default=None, help="Frames of that one shot: 1-100 [default: what is on disk].")
@click.option("--reset-at", default=None, metavar="LIST", help="Cuts of that one shot: 1,50.")
@click.option("--cluster", "cluster_addr", default="local", show_default=True, metavar="local|auto|ray://HOST:PORT",
              help="local: this process, one unit after the other; auto: the running Ray cluster (ray start "
              "--head, RAY_ADDRESS); ray://HOST:PORT: a cluster through the Ray client.")
@click.option("--chunk", type=int, default=None, metavar="N", help="Cut shots into units of N frames [whole shots].")
@click.option("--warmup", default="0", show_default=True, metavar="N|all", help="Frames before a chunk denoised "
              "but not written (never across a cut); all: from the shot's start, exact.")
@click.option("--retries", type=int, default=2, show_default=True, help="Tries again after a worker died or "
              "an I/O error.")
@click.option("--cpus-per-unit", type=float, default=1, show_default=True, help="CPUs a unit asks for (its "
              "OpenCL threads on a CPU node).")
@click.option("--gpus-per-unit", type=float, default=0, show_default=True, help="GPUs a unit asks for "
              "(fractions share one); its GPU id picks the OpenCL device.")
@click.option("--log-dir", default=None, metavar="DIR", help="Write one log per unit (every attempt) here.")
@click.option("--device", default=None, help="OpenCL device spec on every node [SVGF_DEVICE; auto].")
@click.option("--reference", is_flag=True, help="Use the numpy reference denoiser (no OpenCL; slow).")
@click.option("--force", is_flag=True, help="Write every frame again, also existing outputs.")
@click.option("--dry-run", is_flag=True, help="Print the units and exit.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar or summary.")
@_settings_options
def batch(manifest, output, frames, reset_at, cluster_addr, chunk, warmup, retries, cpus_per_unit, gpus_per_unit,
          log_dir, device, reference, force, dry_run, quiet, **kw) -> None:
    """Denoise many shots, or one long shot in chunks, here or on a Ray cluster.

    MANIFEST: a JSON list of shots ({"input": ..., "output": ..., "frames", "reset_at", ...}; see
    cluster/plan.py), or one shot's input pattern with -o. Outputs that exist are finished (they are
    written atomically) and are skipped: run it again to resume. Every path must be the same on every node.
    """
    if cluster_addr != "local":
        _require("cluster", "ray")
    from cluster.plan import PlanError, load_manifest, parse_warmup, plan, shot
    from cluster.runner import BatchError, run_batch

    settings = _settings_from(kw)
    try:
        warmup = parse_warmup(warmup)
    except PlanError as exc:
        raise _bad_parameter(exc, "--warmup") from exc
    if chunk is not None and chunk < 1:
        raise click.BadParameter(f"expected a number of frames >= 1, got {chunk}", param_hint="--chunk")
    try:
        if manifest.lower().endswith(".json"):
            if output or frames or reset_at:
                raise click.UsageError("-o, --frames and --reset-at are for one shot; a manifest gives them per shot")
            shots = load_manifest(manifest)
        else:
            if not output:
                raise click.UsageError("give -o OUTPUT with an input pattern (or a .json manifest)")
            shots = [shot(manifest, output, name="shot", frames=frames, reset_at=reset_at)]
        p = plan(shots, chunk=chunk, warmup=warmup, force=force)
    except PlanError as exc:
        raise InputError(_flagged(exc, _BATCH_FLAGS)) from exc
    if dry_run:
        for line in p.describe():
            click.echo(line)
        return
    if not p.units:
        if not quiet:
            click.echo(f"nothing to do: all {p.frames_total} outputs exist")
        return
    try:
        summary = run_batch(p, cluster_addr, settings=settings, device=device, reference=reference,
                            cpus_per_unit=cpus_per_unit, gpus_per_unit=gpus_per_unit, retries=retries,
                            log_dir=log_dir, progress=not quiet and sys.stderr.isatty())
    except ValueError as exc:
        raise click.UsageError(_flagged(exc, _BATCH_FLAGS)) from exc
    except BatchError as exc:
        click.echo(exc.summary.line(), err=True)
        raise InputError(str(exc)) from exc
    except RuntimeError as exc:  # no Ray cluster there, no OpenCL device
        raise InputError(str(exc)) from exc
    if not quiet:
        click.echo(summary.line())


@cli.command("blender-setup")
@click.option("-o", "--output", default="-", show_default=True, help="Where to write the Blender script (.py); "
              "- for stdout.")
@click.option("--float", "use_float", is_flag=True, help="32-bit float EXR [default: half].")
@click.option("--codec", type=click.Choice(["ZIP", "PIZ", "ZIPS", "RLE", "NONE"], case_sensitive=False),
              default="ZIP", show_default=True, help="EXR codec (lossless ones only).")
@click.option("--samples", type=int, default=None, help="Also set Cycles samples per pixel (1: svgf's input; "
              "adaptive sampling off) [default: leave them].")
@click.option("--render-output", default=None, metavar="PATH", help="Also set the render output path, e.g. "
              "//render/frame_#### [default: leave it].")
@click.option("--no-cryptomatte", is_flag=True, help="Leave Cryptomatte Object as it is.")
@click.option("--no-pass-index", is_flag=True, help="Leave objects without a pass index alone (Object Index "
              "then stays 0 on them).")
@click.option("--all-scenes", is_flag=True, help="Configure every scene of the file [default: the active one].")
@click.option("--denoise-on-complete", default=None, metavar="OUTPUT", help="After an animation render, run "
              "`svgf denoise` on the rendered frames to OUTPUT (a folder or pattern; // is the .blend's folder).")
@click.option("--denoise-arg", "denoise_args", multiple=True, metavar="ARG", help="An extra argument for that "
              "svgf denoise (repeatable), e.g. --denoise-arg=--preset --denoise-arg=quality.")
@click.option("--force", is_flag=True, help="Overwrite OUTPUT if it exists.")
def blender_setup(output, use_float, codec, samples, render_output, no_cryptomatte, no_pass_index, all_scenes,
                  denoise_on_complete, denoise_args, force) -> None:
    """Write a Blender 3.x-5.x script that configures a scene for svgf.

    Multilayer EXR, the passes svgf reads, animated seed, motion blur off, pass indices; optionally a
    handler that denoises the frames when an animation render completes. Run it with
    `blender -b shot.blend --python svgf_setup.py -a`, or in Blender's Text Editor (then save the file).
    """
    from svgf.jobs.blender_setup import SetupOptions, make_script, write_script

    opts = SetupOptions(half=not use_float, codec=codec, samples=samples, cryptomatte=not no_cryptomatte,
                        pass_index=not no_pass_index, render_output=render_output, all_scenes=all_scenes,
                        denoise_on_complete=denoise_on_complete, denoise_args=list(denoise_args))
    try:
        text = make_script(opts)
    except ValueError as exc:
        raise click.UsageError(_flagged(exc, {"samples": "--samples", "codec": "--codec",
                                              "denoise_on_complete": "--denoise-on-complete"})) from exc
    if output == "-":
        click.echo(text, nl=False)
        return
    try:
        path = write_script(text, output, force=force)
    except OSError as exc:
        raise InputError(str(exc)) from exc
    click.echo(f"wrote {path}: run it with  blender -b YOUR.blend --python {path} -a", err=True)


def main(argv: list[str] | None = None) -> None:
    """Entry point; exit codes (docs/design.md §10): 0 ok, 1 usage error, 2 input error."""
    try:
        rv = cli.main(args=argv, prog_name="svgf", standalone_mode=False)
    except click.UsageError as exc:  # bad flag or value: click's own code would be 2
        exc.show()
        sys.exit(1)
    except click.ClickException as exc:  # InputError and friends carry their own code
        exc.show()
        sys.exit(exc.exit_code)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except (click.Abort, KeyboardInterrupt):  # pragma: no cover
        sys.exit(130)
    sys.exit(rv if isinstance(rv, int) else 0)


if __name__ == "__main__":
    main()
