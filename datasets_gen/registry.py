"""The named datasets. Each is a fixed list of (scene, seed, reference spp) sequences at one size and
frame range; the same name always renders the same pixels (the tracer is seeded per frame, pixel and
sample), so a dataset is reproducible from its name alone.

Frame numbers are the scenes' own (`tracer.scenes`: animations are keyed on frames 1-24 and hold
their last key after it, so frames 25-32 of `bench-small` are a static tail: convergence after motion).
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Sequence:
    scene: str
    reference_spp: int
    seed: int = 0


@dataclass(frozen=True)
class Dataset:
    name: str
    description: str
    width: int
    height: int
    frames: tuple[int, ...]
    sequences: tuple[Sequence, ...]
    spp: int = 1  # samples per pixel of the noisy input
    warmup: int = 4  # frames the scoreboard leaves out of its means (history warm-up)
    notes: str = ""
    tags: tuple[str, ...] = field(default_factory=tuple)
    renderer: str = "tracer"  # "tracer" (the OpenCL path tracer) or "blender" (Cycles, datasets_gen.blender_build)

    @property
    def scenes(self) -> list[str]:
        return [s.scene for s in self.sequences]

    def summary(self) -> str:
        spps = sorted({s.reference_spp for s in self.sequences})
        ref = "/".join(str(s) for s in spps)
        return (f"{self.width}x{self.height}, {len(self.frames)} frames, {self.spp} spp, {ref}-spp reference; "
                f"{', '.join(self.scenes)}")


DATASETS: dict[str, Dataset] = {}


def _add(d: Dataset) -> None:
    DATASETS[d.name] = d


_add(Dataset("ci-tiny", "tiny moving Cornell box for tests (seconds)", 64, 64, tuple(range(1, 9)),
             (Sequence("cornell-moving", 64),)))
_add(Dataset(
    "bench-small", "the quality scoreboard's sequences (about an hour on 2 CPU cores)", 320, 180,
    tuple(range(1, 33)),
    (Sequence("cornell-moving", 512), Sequence("room", 256), Sequence("fence", 512)),
    notes="room's reference is 256 spp, not the 512 of the issue, so that the whole dataset renders in about an "
          "hour on a shared 2-core CPU (room cost ~100 ms per sample per 320x180 frame with the binary BVH); its "
          "reference noise caps the PSNR any method can reach against it"))
_add(Dataset(
    "bench-quick", "bench-small's scenes, smaller and shorter, for a scoreboard in minutes", 160, 96,
    tuple(range(1, 17)), (Sequence("cornell-moving", 256), Sequence("room", 128), Sequence("fence", 256)),
    notes="its references are noisier than bench-small's (128-256 spp at a quarter of the pixels): PSNRs are lower "
          "bounds and the reference's own flicker is larger; use it to compare methods, bench-small to quote them"))
_add(Dataset("bench-720p", "720p sequences (hours on a CPU: run in the background or on a GPU)", 1280, 720,
             tuple(range(1, 17)), (Sequence("cornell-moving", 256), Sequence("room", 256),
                                   Sequence("fence", 256))))
_add(Dataset(
    "blender-small", "Blender Cycles sequences that look like users' shots (needs Blender: SVGF_BLENDER)", 160, 96,
    tuple(range(1, 17)),
    (Sequence("mirrors", 256), Sequence("light-sweep", 256), Sequence("pan-thin", 256)),
    renderer="blender",
    notes="rendered by Blender's Cycles on the CPU (datasets_gen/blender_scene.py): mirrors = a mirror sphere, a "
          "gold torus and a glossy cube under a slow pan with a moving sphere; light-sweep = a point light crossing "
          "static columns, camera still; pan-thin = a pan past a fence of thin posts and sub-pixel wires (constant "
          "disocclusion). 1-spp frames with animated seed, 256-spp references with another seed; Blender's own "
          "multilayer files are kept under SCENE/blender/"))


def names() -> list[str]:
    return list(DATASETS)


def get(name: str) -> Dataset:
    if name not in DATASETS:
        raise KeyError(f"unknown dataset {name!r}; have: {', '.join(DATASETS)}")
    return DATASETS[name]
