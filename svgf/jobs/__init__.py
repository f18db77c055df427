"""The application jobs the `svgf` command runs (and the server, the benchmarks and a cluster runner can
call): each works on whole sequences of files, on top of the `denoiser` library.

    denoise.py   plan_denoise / run_denoise: the streaming ``svgf denoise`` loop
    compare.py   compare_sequences: ``svgf compare``'s metrics table, JSON and contact sheet
    render.py    render_sequence: ``svgf render`` (the path tracer to canonical EXRs)
    demo.py      run_demo: ``svgf demo``
    sequence.py  frame sequences on disk: patterns (frame_####.exr), scanning, output paths, overwrite checks
    sheet.py     contact sheets (PNG grids of tonemapped tiles)
    baselines.py Intel OIDN, the per-frame peer of the demo and the benchmarks
    args.py      the text forms of arguments: frame lists (1-100:2), sizes (640x360)
"""
