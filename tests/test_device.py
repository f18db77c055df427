"""Device selection rules (pure, no OpenCL needed) and the program cache."""

from __future__ import annotations

import pytest

from denoiser.device import INSTALL_HINT, DeviceInfo, choose
from denoiser.errors import BuildError, DeviceError, InvalidArgument


def row(p, d, kind, pver="OpenCL 3.0 PoCL 3.0", cu=2, plat="Portable Computing Language", name="cpu"):
    return DeviceInfo(p, d, plat, pver, name, "OpenCL 3.0", kind, cu, 1 << 30)


ROWS = [row(0, 0, "CPU", "OpenCL 3.0 PoCL 3.0-rc2"), row(1, 0, "CPU", "OpenCL 3.0 PoCL 3.1+debian", name="skylake"),
        row(2, 0, "GPU", "OpenCL 3.0 CUDA", plat="NVIDIA CUDA", name="H100")]


def test_gpu_first_then_newest_pocl():
    assert choose(ROWS, None).name == "H100"
    assert choose(ROWS[:2], None).spec == "1:0"  # PoCL 3.1 beats 3.0
    assert choose([row(0, 0, "CPU", cu=2), row(1, 0, "CPU", cu=8)], None).spec == "1:0"


def test_spec_by_index_and_substring():
    assert choose(ROWS, "0:0").spec == "0:0"
    assert choose(ROWS, "nvidia").spec == "2:0"
    assert choose(ROWS, "SKYLAKE").spec == "1:0"
    with pytest.raises(InvalidArgument, match="matches no device; have: 0:0"):
        choose(ROWS, "5:0")
    with pytest.raises(ValueError, match="'amd'"):  # InvalidArgument is a ValueError
        choose(ROWS, "amd")


def test_no_platform_says_what_to_install():
    with pytest.raises(DeviceError, match="pocl-binary-distribution") as err:
        choose([], None)
    assert isinstance(err.value, RuntimeError)
    assert "pip install" in INSTALL_HINT


BROKEN = "__kernel void f(__global float *a) { int x = ; }"
OK = "__kernel void g(__global float *a, int n) { int i = get_global_id(0); if (i < n) a[i] = 1.0f; }"


def _stub_sources(monkeypatch, tmp_path, text):
    """Make `Device.program` compile `text` whatever file it is asked for."""
    import types

    import denoiser.device as device_mod

    stub = types.SimpleNamespace(source=lambda name: text, build_source=lambda name: text,
                                 include_dir=lambda *a: tmp_path)
    monkeypatch.setattr(device_mod, "kernels", stub)
    return device_mod


def test_a_failed_build_names_the_file_and_the_device_and_keeps_the_log(cl_device, monkeypatch, tmp_path):
    device_mod = _stub_sources(monkeypatch, tmp_path, BROKEN)
    dev = device_mod.Device(cl_device.info)  # its own cache
    with pytest.raises(BuildError) as err:
        dev.program("broken.cl", {"SWEEP": 1})
    e = err.value
    assert isinstance(e, DeviceError) and isinstance(e, RuntimeError)
    assert "broken.cl" in str(e) and cl_device.info.name in str(e)
    assert "BUILD_PROGRAM_FAILURE" in str(e) and e.build_log  # the compiler's own words
    assert type(e.__cause__).__module__.startswith("pyopencl")


def test_a_failed_launch_is_a_device_error(cl_device, monkeypatch, tmp_path):
    device_mod = _stub_sources(monkeypatch, tmp_path, OK)
    dev = device_mod.Device(cl_device.info)
    kernel = dev.program("ok.cl").g
    with pytest.raises(DeviceError, match="launch of kernel g .*INVALID_KERNEL_ARGS"):
        dev.enqueue(kernel, (64,))  # no arguments set
    with pytest.raises(DeviceError, match="launch of kernel g .*arg#2"):
        dev.enqueue(kernel, (64,), None, 64)  # a Python int where the kernel takes a 4-byte int


def test_a_device_that_went_away_is_a_device_error(cl_device):
    import dataclasses

    from denoiser.device import Device

    with pytest.raises(DeviceError, match="is gone"):
        Device(dataclasses.replace(cl_device.info, device_index=99))
    with pytest.raises(InvalidArgument, match="SVGF_VECTOR_WIDTH"):
        Device(cl_device.info, vector_width=3)


def test_the_server_maps_device_errors_by_type():
    from pathlib import Path

    from server.engine import RemoteDeviceError, is_device_error

    assert is_device_error(DeviceError("x")) and is_device_error(BuildError("x", "log"))
    assert is_device_error(RemoteDeviceError("x")) and isinstance(RemoteDeviceError("x"), DeviceError)
    assert not is_device_error(InvalidArgument("x")) and not is_device_error(RuntimeError("x"))
    server = Path(__file__).resolve().parents[1] / "server"
    importers = [p.name for p in server.glob("*.py") if "import pyopencl" in p.read_text()]
    assert importers == [], f"server modules import pyopencl: {importers}"


def test_programs_are_built_once_per_device(cl_device):
    from denoiser.params import prelude
    from denoiser.passes import build_defines

    a = cl_device.program("outlier.cl", build_defines(), prelude())
    b = cl_device.program("outlier.cl", build_defines(), prelude())
    assert a is b
    assert cl_device.program("outlier.cl", {**build_defines(), "EXTRA": 1}, prelude()) is not a
    assert "vector width" in cl_device.describe()


def test_missing_kernel_source_lists_what_exists():
    import kernels

    with pytest.raises(FileNotFoundError, match="atrous.cl"):
        kernels.source("nope.cl")


def test_local_sizes_are_explicit_capped_and_overridable():
    from denoiser.device import LOCAL_SIZES, _local_sizes

    assert _local_sizes("CPU", None, 4096) == LOCAL_SIZES["CPU"]
    assert _local_sizes("GPU", "32x4", 1024)[2] == (32, 4)
    assert _local_sizes("GPU", "32x4", 1024)[1] == LOCAL_SIZES["GPU"][1]
    assert _local_sizes("CPU", "256, 16x16", 64) == {1: (64,), 2: (4, 16)}  # capped at the device's maximum
    with pytest.raises(InvalidArgument, match="SVGF_LOCAL_SIZE"):
        _local_sizes("CPU", "8x", 4096)


def test_launch_shape_rounds_the_grid_up(cl_device):
    glob, local = cl_device.launch_shape((81, 45))
    assert all(g % lo == 0 and g >= n and g - n < lo for g, lo, n in zip(glob, local, (81, 45), strict=True))


def test_program_cache_is_bounded_lru(cl_device, monkeypatch):
    import denoiser.device as device_mod
    from denoiser.params import prelude
    from denoiser.passes import build_defines

    monkeypatch.setattr(device_mod, "PROGRAM_CACHE_SIZE", 2)
    dev = device_mod.Device(cl_device.info)  # its own cache
    d, pre = build_defines(), prelude()
    a = dev.program("pack.cl", {**d, "SWEEP": 1}, pre)
    b = dev.program("pack.cl", {**d, "SWEEP": 2}, pre)
    assert dev.program("pack.cl", {**d, "SWEEP": 1}, pre) is a  # a hit refreshes it
    dev.program("pack.cl", {**d, "SWEEP": 3}, pre)  # evicts 2, the least recently used
    assert len(dev._programs) == 2
    assert dev.program("pack.cl", {**d, "SWEEP": 1}, pre) is a
    assert dev.program("pack.cl", {**d, "SWEEP": 2}, pre) is not b  # rebuilt


def test_a_common_h_in_the_working_folder_does_not_shadow_the_kernels_header(cl_device, monkeypatch, tmp_path):
    """The OpenCL compiler looks for quoted includes in the process's working folder before -I folders:
    the kernels are compiled with their headers written in, so a user's own common.h changes nothing."""
    import secrets

    import denoiser.device as device_mod

    (tmp_path / "common.h").write_text('#error "the working folder\'s common.h was included"\n')
    monkeypatch.chdir(tmp_path)
    from denoiser import params
    from denoiser.passes import build_defines

    dev = device_mod.Device(cl_device.info)  # its own program cache
    nonce = secrets.randbits(31)  # a build option of its own: PoCL's kernel cache cannot answer it
    assert dev.program("temporal.cl", {**build_defines(), "SVGF_TEST_NONCE": nonce}, params.prelude()) is not None
    assert dev.program("trace.cl", {"SVGF_TEST_NONCE": nonce}) is not None
