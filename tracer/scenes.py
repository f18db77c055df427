"""Built-in scenes as code. Add one with ``@register("name", "one line")`` on a function -> Scene.

Units are metres, y is up. Frame numbers match ``svgf render --frames`` (default 1-24).
"""

from __future__ import annotations

from collections.abc import Callable

from tracer.geometry import box, cylinder, icosphere, quad
from tracer.scene import CameraKey, Material, Object, Scene, Sky, Transform

_REGISTRY: dict[str, tuple[Callable[[], Scene], str]] = {}


def register(name: str, description: str):
    def deco(fn: Callable[[], Scene]):
        _REGISTRY[name] = (fn, description)
        return fn

    return deco


def names() -> list[str]:
    return list(_REGISTRY)


def describe() -> dict[str, str]:
    return {k: d for k, (_, d) in _REGISTRY.items()}


def get(name: str) -> Scene:
    if name not in _REGISTRY:
        raise KeyError(f"unknown scene {name!r}; have: {', '.join(_REGISTRY)}")
    return _REGISTRY[name][0]()


WHITE = Material((0.725, 0.71, 0.68))
RED = Material((0.63, 0.065, 0.05))
GREEN = Material((0.14, 0.45, 0.091))
BLACK_LIGHT = (0.0, 0.0, 0.0)


def _light(emission) -> Material:
    return Material((0.0, 0.0, 0.0), emission=tuple(emission))


def _cornell_walls(light_emission=(17.0, 12.0, 4.0)) -> list[Object]:
    """The classic box: x, z in [-1, 1], y in [0, 2], open towards +z, a ceiling light."""
    return [
        Object("floor", quad((-1, 0, -1), (0, 0, 2), (2, 0, 0)), WHITE),
        Object("ceiling", quad((-1, 2, -1), (2, 0, 0), (0, 0, 2)), WHITE),
        Object("back", quad((-1, 0, -1), (2, 0, 0), (0, 2, 0)), WHITE),
        Object("left", quad((-1, 0, -1), (0, 2, 0), (0, 0, 2)), RED),
        Object("right", quad((1, 0, -1), (0, 0, 2), (0, 2, 0)), GREEN),
        Object("light", quad((-0.25, 1.999, -0.2), (0, 0, 0.4), (0.5, 0, 0)), _light(light_emission)),
    ]


@register("cornell", "static Cornell box: two boxes, one ceiling light")
def cornell() -> Scene:
    objs = _cornell_walls() + [
        Object("tall-box", box((0, 0.6, 0), (0.6, 1.2, 0.6)), WHITE,
               {1: Transform((-0.33, 0, -0.3), (0, 17, 0))}),
        Object("short-box", box((0, 0.3, 0), (0.6, 0.6, 0.6)), WHITE,
               {1: Transform((0.35, 0, 0.35), (0, -17, 0))}),
    ]
    return Scene("cornell", objs, {1: CameraKey((0, 1, 3.9), (0, 1, 0), 39.0)},
                 description=_REGISTRY["cornell"][1])


@register("cornell-moving", "Cornell box, a glossy sphere moving left to right, camera panning")
def cornell_moving() -> Scene:
    objs = _cornell_walls() + [
        Object("tall-box", box((0, 0.6, 0), (0.6, 1.2, 0.6)), WHITE,
               {1: Transform((-0.45, 0, -0.45), (0, 17, 0))}),
        Object("sphere", icosphere((0, 0, 0), 0.3, 3), Material((0.9, 0.6, 0.2), "metal", roughness=0.35),
               {1: Transform((-0.55, 0.3, 0.45)), 24: Transform((0.6, 0.3, 0.25))}),
    ]
    cam = {1: CameraKey((-0.35, 1, 3.9), (0, 1, 0), 39.0), 24: CameraKey((0.35, 1.05, 3.9), (0, 1, 0), 39.0)}
    return Scene("cornell-moving", objs, cam, description=_REGISTRY["cornell-moving"][1])


@register("room", "interior lit by one small ceiling light, glossy floor, camera dolly past a pillar")
def room() -> Scene:
    wall = Material((0.7, 0.68, 0.62))
    floor = Material((0.45, 0.3, 0.2), "glossy", roughness=0.3, specular=0.04)
    objs = [
        Object("walls", box((0, 1.5, 0), (8, 3, 6)), wall),
        Object("floor", quad((-4, 0.002, -3), (0, 0, 6), (8, 0, 0)), floor),
        Object("light", quad((-0.3, 2.99, -0.8), (0.6, 0, 0), (0, 0, 0.6)), _light((60.0, 55.0, 45.0))),
        Object("table-top", box((0.8, 0.75, -1.2), (1.6, 0.06, 0.9)), Material((0.5, 0.35, 0.25))),
        Object("table-legs", _table_legs((0.8, 0, -1.2), (1.5, 0.8), 0.72), Material((0.2, 0.2, 0.2))),
        Object("metal-ball", icosphere((0.5, 0.98, -1.1), 0.2, 3),
               Material((0.95, 0.93, 0.88), "metal", roughness=0.15)),
        Object("cabinet", box((-2.8, 0.9, -2.4), (1.2, 1.8, 0.6)), Material((0.25, 0.4, 0.6))),
        Object("column", cylinder((2.6, 1.5, -2.0), 0.3, 3.0, 24), Material((0.8, 0.8, 0.8))),
        Object("pillar", box((-0.6, 1.5, 1.2), (0.4, 3.0, 0.4)), Material((0.6, 0.2, 0.15))),
        Object("ball", icosphere((-1.5, 0.35, -0.8), 0.35, 3),
               Material((0.2, 0.6, 0.3), "glossy", roughness=0.2)),
    ]
    cam = {1: CameraKey((-2.2, 1.5, 2.8), (-0.2, 1.0, -1.5), 55.0),
           24: CameraKey((1.4, 1.5, 2.8), (0.6, 1.0, -1.5), 55.0)}
    return Scene("room", objs, cam, sky=Sky((0.0, 0.0, 0.0)), description=_REGISTRY["room"][1])


def _table_legs(center, size, height):
    from tracer.scene import Mesh

    cx, _, cz = center
    sx, sz = size[0] / 2 - 0.05, size[1] / 2 - 0.05
    legs = [box((cx + ax * sx, height / 2, cz + az * sz), (0.06, height, 0.06))
            for ax in (-1, 1) for az in (-1, 1)]
    return Mesh.concatenate(legs)


@register("fence", "a light moving behind a fence: shadows sweep while the geometry stays still")
def fence() -> Scene:
    from tracer.scene import Mesh

    posts = Mesh.concatenate([box((x, 0.75, 0), (0.12, 1.5, 0.12)) for x in
                              [-3 + 0.45 * i for i in range(14)]])
    rails = Mesh.concatenate([box((0, y, 0.08), (6.2, 0.08, 0.04)) for y in (0.4, 1.2)])
    objs = [
        Object("ground", quad((-8, 0, -6), (0, 0, 14), (16, 0, 0)), Material((0.6, 0.6, 0.58))),
        Object("wall", quad((-8, 0, -4), (16, 0, 0), (0, 5, 0)), Material((0.65, 0.6, 0.55))),
        Object("posts", posts, Material((0.55, 0.4, 0.25))),
        Object("rails", rails, Material((0.55, 0.4, 0.25))),
        Object("light", quad((-0.2, -0.2, 0), (0.4, 0, 0), (0, 0.4, 0)), _light((80.0, 70.0, 55.0)),
               {1: Transform((-3.0, 1.0, -1.5)), 24: Transform((3.0, 1.0, -1.5))}),
    ]
    cam = {1: CameraKey((0, 2.2, 6.5), (0, 0.6, 0), 50.0)}
    return Scene("fence", objs, cam, sky=Sky((0.02, 0.025, 0.04)), description=_REGISTRY["fence"][1])


def furnace_scene(albedo: float = 0.5, emission: float = 1.0, kind: str = "diffuse",
                  roughness: float = 0.5) -> Scene:
    """A closed cube, every face the same emitting material: radiance E·(1 + a + ... + a^depth)."""
    m = Material((albedo,) * 3, kind, roughness=roughness, emission=(emission,) * 3)
    return Scene("furnace", [Object("enclosure", box((0, 0, 0), (2, 2, 2)), m)],
                 {1: CameraKey((0.1, -0.2, 0.3), (0.4, 0.3, -1.0), 60.0)},
                 description=_REGISTRY["furnace"][1])


@register("furnace", "closed white diffuse enclosure, albedo 0.5 and emission 1 everywhere (tests)")
def furnace() -> Scene:
    return furnace_scene()
