#!/usr/bin/env bash
# GPU check, one script, under 5 minutes: on an NVIDIA machine, make the NVIDIA OpenCL driver visible
# when it is installed but not registered, select it, run the OpenCL-vs-numpy twin tests and the
# launch-size matrix on it, then print the denoiser's speed at 720p and 1080p, the tracer's speed, and
# OIDN (pyoidn) on the same GPU when it has a CUDA device. Anywhere else it says "no GPU found" and
# exits 0. Run from the repository root in the project's venv:
#
#     bash benchmarks/gpu_check.sh            # or: SVGF_GPU_CHECK_QUICK=1 for the tests only
set -uo pipefail
cd "$(dirname "$0")/.." || exit 1
PY=${PYTHON:-python}
out=${OUT:-benchmarks/results}
mkdir -p "$out"

echo "== GPU check: $(date -u +%FT%TZ) on $(hostname)"
if command -v nvidia-smi >/dev/null 2>&1; then
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
fi

# 1. the NVIDIA OpenCL ICD: registered in /etc/OpenCL/vendors, or point the loader at our own folder
lib=""
for cand in libnvidia-opencl.so.1 /usr/lib/x86_64-linux-gnu/libnvidia-opencl.so.1 /usr/lib64/libnvidia-opencl.so.1 \
    /usr/local/nvidia/lib64/libnvidia-opencl.so.1 /usr/lib/wsl/lib/libnvidia-opencl.so.1; do
    if [ -e "$cand" ] || ldconfig -p 2>/dev/null | grep -q "$(basename "$cand")"; then
        lib=$cand
        break
    fi
done
if [ -n "$lib" ] && ! grep -qs nvidia /etc/OpenCL/vendors/*.icd; then
    vendors=$(mktemp -d)
    echo "$lib" >"$vendors/nvidia.icd"
    for f in /etc/OpenCL/vendors/*.icd; do [ -e "$f" ] && cp "$f" "$vendors/"; done
    export OCL_ICD_VENDORS=$vendors
    echo "NVIDIA OpenCL driver $lib was not registered: using OCL_ICD_VENDORS=$vendors"
fi

"$PY" -m svgf devices 2>/dev/null || "$PY" -c "import svgf.cli; svgf.cli.main()" devices || true
if ! "$PY" - <<'EOF'
import sys
from denoiser.device import list_devices
gpus = [r for r in list_devices() if r.kind == "GPU"]
print("GPUs:", "; ".join(f"{r.spec} {r.platform} / {r.name}" for r in gpus) or "none")
sys.exit(0 if gpus else 1)
EOF
then
    echo "no GPU found: nothing to check (the CPU suite is the README's test command)"
    exit 0
fi
export SVGF_DEVICE=${SVGF_DEVICE:-GPU-first}
if [ "$SVGF_DEVICE" = "GPU-first" ]; then unset SVGF_DEVICE; fi  # the default rule picks the first GPU

# 2. correctness on the GPU: every pass against its numpy twin, the pipeline scenarios, the size matrix
timeout 240 "$PY" -m pytest -q -x tests/test_passes.py tests/test_pipeline.py -p no:cacheprovider 2>&1 | tail -8
rc=${PIPESTATUS[0]}
timeout 120 "$PY" -m pytest -q -x tests/test_launch_sizes.py -k "GPU and not code_path" -p no:cacheprovider 2>&1 | tail -8
[ "${PIPESTATUS[0]}" = 0 ] || rc=1
echo "correctness: pytest exit $rc"
[ "${SVGF_GPU_CHECK_QUICK:-0}" = 1 ] && exit "$rc"

# 3. speed: denoiser at 720p and 1080p (per pass, ms/MP), the tracer, OIDN on the same GPU
timeout 120 "$PY" benchmarks/denoise_speed.py --sizes 1280x720,1920x1080 --frames 30 --oidn-frames 0 \
    --json "$out/denoise_speed_gpu.json" 2>&1 | tail -12
timeout 60 "$PY" benchmarks/tracer_speed.py --size 1280x720 --repeat 5 --scenes room,cornell \
    --out "$out/tracer_speed_gpu.json" 2>&1 | tail -6
timeout 60 "$PY" - <<'EOF'
import time

import numpy as np

try:
    import pyoidn

    if not pyoidn.Device.is_cuda_available():
        raise RuntimeError("no CUDA device for OIDN")
    dev = pyoidn.Device(pyoidn.OIDN_DEVICE_TYPE_CUDA)
    dev.commit()
except Exception as exc:  # no pyoidn, or no CUDA device for it
    print(f"OIDN on the GPU: not available ({type(exc).__name__}: {exc})")
    raise SystemExit(0)
for w, h in ((1280, 720), (1920, 1080)):
    rng = np.random.default_rng(0)
    imgs = {"color": rng.random((h, w, 3), np.float32), "albedo": np.full((h, w, 3), 0.5, np.float32),
            "normal": np.dstack([np.zeros((h, w, 2), np.float32), np.ones((h, w, 1), np.float32)]),
            "output": np.zeros((h, w, 3), np.float32)}
    filt = pyoidn.Filter(dev, "RT")
    for name, img in imgs.items():
        buf = pyoidn.Buffer(dev, img.nbytes)
        buf.write(0, img.nbytes, np.ascontiguousarray(img))
        filt.set_image(name, buf, pyoidn.OIDN_FORMAT_FLOAT3, w, h)
    filt.set_bool("hdr", True)
    filt.set_quality(pyoidn.OIDN_QUALITY_BALANCED)
    filt.commit()
    filt.execute()
    dev.wait()
    t0 = time.perf_counter()
    for _ in range(10):
        filt.execute()
    dev.wait()
    print(f"OIDN balanced (CUDA) {w}x{h}: {(time.perf_counter() - t0) / 10 * 1e3:.2f} ms/frame")
EOF
exit "$rc"
