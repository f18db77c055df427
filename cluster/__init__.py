"""Scale-out of the sequence jobs over many processes or machines.

    plan.py    shots (a manifest or one long shot) -> units (whole shots, or chunks with warm-up frames);
               which outputs exist already. Pure Python, no engine.
    unit.py    run_unit: one unit in the current process (read, denoise, write the unit's outputs).
    runner.py  run_batch: the units in this process (``local``) or as Ray tasks (``auto``, ``ray://...``),
               with retries, progress, per-unit logs and a summary. Ray is imported only there, lazily.

``cluster`` builds on the library and the jobs (``denoiser``, ``svgf.jobs``, ``tracer``); neither the
library nor the jobs import it.
"""
