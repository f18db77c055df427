"""Scene description: materials, meshes, objects with keyed rigid transforms, camera path.

Everything is plain data (frozen dataclasses + numpy arrays); `tracer.pathtracer` turns a `Scene`
into device buffers. Frame numbers are the same integers the CLI's ``--frames`` uses; keys are
interpolated linearly between the two nearest keyed frames and held constant outside them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tracer.animation import Keyed, rotation_matrix

# Material kinds (mirrored as MAT_* in kernels/trace_bsdf.h)
DIFFUSE, GLOSSY, METAL = 0, 1, 2
KINDS = {"diffuse": DIFFUSE, "glossy": GLOSSY, "metal": METAL}


@dataclass(frozen=True)
class Material:
    """A surface.

    kind: ``"diffuse"`` (Lambert, `albedo`), ``"glossy"`` (Lambert base `albedo` under a GGX
        dielectric coat of normal-incidence reflectance `specular`), ``"metal"`` (GGX with Schlick
        Fresnel, F0 = `albedo`).
    roughness: perceptual roughness in [0,1]; the GGX alpha is ``roughness**2`` (clamped >= 1e-3).
    emission: emitted radiance (two-sided); any non-zero emission makes the surface an area light
        that next-event estimation samples.
    """

    albedo: tuple[float, float, float] = (0.8, 0.8, 0.8)
    kind: str = "diffuse"
    roughness: float = 0.5
    specular: float = 0.04
    emission: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind: expected one of {', '.join(KINDS)}, got {self.kind!r}")
        if not all(0.0 <= a <= 1.0 for a in self.albedo):
            raise ValueError(f"albedo: expected values in [0,1], got {self.albedo}")
        if not 0.0 <= self.roughness <= 1.0:
            raise ValueError(f"roughness: expected [0,1], got {self.roughness}")

    @property
    def is_emissive(self) -> bool:
        return max(self.emission) > 0.0

    def gbuffer_albedo(self) -> tuple[float, float, float]:
        """The G-buffer albedo (docs/design.md §3.4): diffuse albedo; metal: F0; glossy: F0 + (1-F0)·albedo."""
        if self.kind == "metal":
            return self.albedo
        if self.kind == "glossy":
            s = self.specular
            return tuple(s + (1.0 - s) * a for a in self.albedo)
        return self.albedo


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh: vertices (V,3) float, faces (F,3) int, optional per-vertex normals (V,3)."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None

    def __post_init__(self):
        v = np.ascontiguousarray(self.vertices, dtype=np.float32)
        f = np.ascontiguousarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices: expected (V,3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"faces: expected (F,3) with F >= 1, got {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError("faces: vertex index out of range")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        if self.normals is not None:
            n = np.ascontiguousarray(self.normals, dtype=np.float32)
            if n.shape != v.shape:
                raise ValueError(f"normals: expected {v.shape}, got {n.shape}")
            n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            object.__setattr__(self, "normals", n.astype(np.float32))

    def __len__(self) -> int:
        return len(self.faces)

    def triangles(self) -> np.ndarray:
        """(F,3,3) float32 corner positions."""
        return self.vertices[self.faces]

    def corner_normals(self) -> np.ndarray:
        """(F,3,3) float32 shading normals per corner (geometric normal where none were given)."""
        if self.normals is not None:
            return self.normals[self.faces]
        t = self.triangles().astype(np.float64)
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        return np.repeat(n[:, None, :], 3, axis=1).astype(np.float32)

    def flat(self) -> Mesh:
        """The same triangles with unshared vertices carrying the face normals."""
        t = self.triangles()
        faces = np.arange(3 * len(t)).reshape(-1, 3)
        return Mesh(t.reshape(-1, 3), faces, self.corner_normals().reshape(-1, 3))

    @staticmethod
    def concatenate(meshes: list[Mesh]) -> Mesh:
        """One mesh of all `meshes` (flat normals for those without vertex normals, if any have them)."""
        if any(m.normals is not None for m in meshes):
            meshes = [m if m.normals is not None else m.flat() for m in meshes]
        verts, faces, norms, off = [], [], [], 0
        for m in meshes:
            verts.append(m.vertices)
            faces.append(m.faces + off)
            norms.append(m.normals if m.normals is not None else None)
            off += len(m.vertices)
        normals = np.concatenate(norms) if all(n is not None for n in norms) else None
        return Mesh(np.concatenate(verts), np.concatenate(faces), normals)


@dataclass(frozen=True)
class Transform:
    """A rigid transform with uniform or per-axis scale: ``x' = R(rotate) · (scale * x) + translate``.

    rotate: Euler angles in degrees about x, then y, then z (applied in that order).
    """

    translate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: tuple[float, float, float] | float = 1.0

    def vector(self) -> np.ndarray:
        s = self.scale if isinstance(self.scale, tuple) else (self.scale,) * 3
        return np.array([*self.translate, *self.rotate, *s], dtype=np.float64)

    @staticmethod
    def from_vector(v: np.ndarray) -> Transform:
        return Transform(tuple(v[0:3]), tuple(v[3:6]), tuple(v[6:9]))

    def matrix(self) -> np.ndarray:
        """4x4 object-to-world matrix (float64)."""
        v = self.vector()
        m = np.eye(4)
        m[:3, :3] = rotation_matrix(v[3:6]) @ np.diag(v[6:9])
        m[:3, 3] = v[0:3]
        return m


@dataclass(frozen=True)
class Object:
    """A mesh with a material and a keyed transform ``{frame: Transform}`` (empty: identity)."""

    name: str
    mesh: Mesh
    material: Material
    keys: dict[int, Transform] = field(default_factory=dict)

    def transform(self, frame: float) -> np.ndarray:
        """4x4 object-to-world matrix at `frame` (linear interpolation of the keyed components)."""
        if not self.keys:
            return np.eye(4)
        vec = Keyed({k: t.vector() for k, t in self.keys.items()}).at(frame)
        return Transform.from_vector(vec).matrix()

    @property
    def is_static(self) -> bool:
        vecs = [t.vector() for t in self.keys.values()]
        return all(np.allclose(v, vecs[0]) for v in vecs)


@dataclass(frozen=True)
class CameraKey:
    """A pinhole camera: eye, look-at target, world up, vertical field of view in degrees."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fov: float = 40.0
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)

    def vector(self) -> np.ndarray:
        return np.array([*self.eye, *self.target, self.fov, *self.up], dtype=np.float64)


@dataclass(frozen=True)
class Sky:
    """Background radiance: `horizon` at the horizon blending to `zenith` straight up (constant if equal)."""

    zenith: tuple[float, float, float] = (0.0, 0.0, 0.0)
    horizon: tuple[float, float, float] | None = None

    def colors(self) -> tuple[np.ndarray, np.ndarray]:
        z = np.array(self.zenith, dtype=np.float32)
        h = z if self.horizon is None else np.array(self.horizon, dtype=np.float32)
        return z, h


@dataclass(frozen=True)
class Scene:
    """Objects, a keyed camera path ``{frame: CameraKey}``, a sky, and the default frame range."""

    name: str
    objects: list[Object]
    camera: dict[int, CameraKey]
    sky: Sky = Sky()
    frames: tuple[int, int] = (1, 24)
    description: str = ""

    def __post_init__(self):
        if not self.objects:
            raise ValueError("objects: a scene needs at least one object")
        if not self.camera:
            raise ValueError("camera: a scene needs at least one camera key")
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError(f"objects: names must be unique, got {names}")

    def camera_at(self, frame: float) -> CameraKey:
        v = Keyed({k: c.vector() for k, c in self.camera.items()}).at(frame)
        return CameraKey(tuple(v[0:3]), tuple(v[3:6]), float(v[6]), tuple(v[7:10]))

    def object_id(self, name: str) -> int:
        """The G-buffer object id of `name` (1-based index in `objects`; 0 is the background)."""
        for i, o in enumerate(self.objects):
            if o.name == name:
                return i + 1
        raise KeyError(f"no object {name!r}; have {[o.name for o in self.objects]}")

    def transform(self, object_id: int, frame: float) -> np.ndarray:
        """4x4 object-to-world matrix of object `object_id` (1-based) at `frame`."""
        return self.objects[object_id - 1].transform(frame)
