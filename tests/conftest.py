"""Shared fixtures: the OpenCL device (tests that need it skip with the reason when there is none)."""

from __future__ import annotations

import pytest


def _device_or_reason():
    try:
        from denoiser.device import Device

        return Device.select(), None
    except Exception as exc:  # no platform, no device, build failure
        return None, f"no usable OpenCL device: {exc}"


_DEV, _REASON = None, None


@pytest.fixture(scope="session")
def cl_device():
    global _DEV, _REASON
    if _DEV is None and _REASON is None:
        _DEV, _REASON = _device_or_reason()
    if _DEV is None:
        pytest.skip(_REASON)
    return _DEV


@pytest.fixture(params=["opencl", "numpy"])
def impl(request):
    """Scenario tests run on both implementations: the OpenCL device, or None for the numpy twin."""
    return request.getfixturevalue("cl_device") if request.param == "opencl" else None
