"""Named, deterministic datasets (scene x camera/object path x frames x size x reference spp), and the
synthetic sequences of the tests and benchmarks (`datasets_gen.synthetic`). May import `tracer` and
`denoiser` (docs/design.md §2.2).

    from datasets_gen import build, get, names
    manifest = build("ci-tiny")          # renders what is missing, returns the manifest dict
"""

from datasets_gen.build import build, dataset_dir, default_root, load_manifest
from datasets_gen.registry import DATASETS, Dataset, Sequence, get, names

__all__ = ["DATASETS", "Dataset", "Sequence", "build", "dataset_dir", "default_root", "get", "load_manifest",
           "names"]
