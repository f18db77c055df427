"""The `svgf` command line (see `svgf --help`)."""
