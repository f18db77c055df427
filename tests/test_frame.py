"""Frame / GBuffer: validation names the field; non-finite values are sanitized and counted."""

from __future__ import annotations

import numpy as np
import pytest

from denoiser import Frame, GBuffer

F = np.float32


def gb(h=4, w=6, **kw):
    d = dict(normal=np.tile(np.array([0, 0, 1], F), (h, w, 1)), depth=np.full((h, w), 2.0, F))
    d.update(kw)
    return GBuffer(**d)


@pytest.mark.parametrize("kw,msg", [
    ({"depth": np.ones((4, 6, 1), F)}, "depth: expected a 2-D"),
    ({"depth": np.ones((4, 6), np.float64)}, "depth: expected dtype float32, got float64"),
    ({"normal": np.ones((4, 5, 3), F)}, r"normal: expected shape \(4, 6, 3\), got \(4, 5, 3\)"),
    ({"albedo": np.ones((4, 6), F)}, "albedo: expected shape"),
    ({"motion": np.ones((4, 6, 3), F)}, r"motion: expected shape \(4, 6, 2\)"),
    ({"object_id": np.ones((4, 6), np.int32)}, "object_id: expected dtype uint32"),
    ({"emission": [[0.0]]}, "emission: expected a numpy array"),
])
def test_gbuffer_validation_names_the_field(kw, msg):
    with pytest.raises(ValueError, match=msg):
        gb(**kw)


def test_frame_validation():
    g = gb()
    with pytest.raises(ValueError, match=r"color: expected shape \(4, 6, 3\)"):
        Frame(np.zeros((4, 7, 3), F), g)
    with pytest.raises(ValueError, match="gbuffer: expected a GBuffer"):
        Frame(np.zeros((4, 6, 3), F), None)
    f = Frame(np.zeros((4, 6, 3), F), g, index=3)
    with pytest.raises(ValueError, match="depth: expected resolution 8x4"):
        f.validate(4, 8)
    assert (f.width, f.height, f.index) == (6, 4, 3)


def test_sanitizing_counts_and_does_not_touch_the_input():
    c = np.ones((4, 6, 3), F)
    c[0, 0, 0] = np.nan
    c[1, 1, 1] = np.inf
    c[2, 2, 2] = -1
    d = np.full((4, 6), 2.0, F)
    d[0, 1] = np.nan
    d[0, 2] = -3
    d[0, 3] = np.inf  # a miss, not an error
    a = np.full((4, 6, 3), 0.5, F)
    a[3, 3] = 1.5  # clamped to 1, not counted
    f = Frame(c, gb(depth=d, albedo=a))
    assert f.stats == {"color": 3, "depth": 2}
    assert f.sanitized == 5
    assert np.isfinite(f.color).all() and f.color.min() == 0
    assert np.isnan(c[0, 0, 0])  # the caller's array is left alone
    assert f.gbuffer.miss_mask().sum() == 3
    assert f.gbuffer.albedo.max() == 1.0


def test_values_past_the_ceilings_are_clamped_and_counted():
    from denoiser.frame import EMISSION_CEILING, MOTION_CEILING, VALUE_CEILING

    c = np.ones((4, 6, 3), F)
    c[0, 0] = 1e36  # finite, but its square overflows float32
    e = np.zeros((4, 6, 3), F)
    e[1, 1, 0] = 3e38
    n = np.zeros((4, 6, 3), F)
    n[..., 2] = 1
    n[2, 2] = (1e30, 0, 1e30)
    n[2, 3] = (np.nan, 0, 1)
    m = np.zeros((4, 6, 2), F)
    m[3, 3] = (-1e30, 5)
    f = Frame(c, gb(emission=e, normal=n, motion=m))
    assert f.stats == {"color": 3, "emission": 1, "normal": 2, "motion": 1}
    assert f.color.max() == F(VALUE_CEILING) and f.gbuffer.emission.max() == F(EMISSION_CEILING)
    np.testing.assert_allclose(f.gbuffer.normal[2, 2], (2 ** -0.5, 0, 2 ** -0.5), rtol=1e-6)
    assert (f.gbuffer.normal[2, 3] == 0).all()  # not a direction: a miss
    assert f.gbuffer.motion[3, 3, 0] == -F(MOTION_CEILING) and f.gbuffer.motion[3, 3, 1] == 5
    assert c[0, 0, 0] == F(1e36) and n[2, 2, 0] == F(1e30)  # the caller's arrays are left alone
