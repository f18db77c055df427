"""The library's error types, so applications map failures by type without importing pyopencl.

- `DenoiserError`: the base of every error the library raises on purpose.
- `InvalidArgument` (also a `ValueError`): a bad argument or input; the message names the field
  (``"depth: expected shape (4, 6), got (4, 5)"``), never a command-line flag.
- `DeviceError` (also a `RuntimeError`): the OpenCL runtime failed (no platform, a build, an
  allocation, a launch); the pyopencl error is its ``__cause__``. `BuildError`, a kernel file that
  did not compile, also carries the compiler's log.

`is_device_failure` tells an application whether an exception is the device's without importing
pyopencl itself.
"""

from __future__ import annotations

import contextlib


class DenoiserError(Exception):
    """Base of the library's errors."""


class InvalidArgument(DenoiserError, ValueError):
    """A bad argument or input; the message names the field and what was expected."""


class DeviceError(DenoiserError, RuntimeError):
    """The OpenCL runtime failed; ``__cause__`` is the pyopencl error."""


class BuildError(DeviceError):
    """A kernel file failed to build on a device; `build_log` is the compiler's output ("" if none)."""

    def __init__(self, message: str, build_log: str = ""):
        super().__init__(message)
        self.build_log = build_log


def is_device_failure(exc: BaseException) -> bool:
    """True for a `DeviceError`, and for a pyopencl error that reached the caller unwrapped."""
    return isinstance(exc, DeviceError) or _is_cl_error(exc)


@contextlib.contextmanager
def device_errors(what: str):
    """Re-raise any pyopencl error inside the block as `DeviceError` ("<what>: <error>")."""
    try:
        yield
    except DenoiserError:
        raise
    except Exception as exc:
        if _is_cl_error(exc):
            raise DeviceError(f"{what}: {exc}") from exc
        raise


def _is_cl_error(exc: BaseException) -> bool:
    try:
        import pyopencl as cl
    except ImportError:  # pragma: no cover - pyopencl is a core dependency
        return False
    return isinstance(exc, cl.Error)
