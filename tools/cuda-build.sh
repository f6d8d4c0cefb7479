#!/usr/bin/env bash
# Builds the `cuda` feature on a machine without a GPU or a CUDA install, as CI does:
#   1. the CUDA 13 compiler, headers and libraries from PyPI's nvidia-* wheels, into .venv-cuda;
#   2. `cargo build --release --features cuda`: candle's CUDA kernels compiled by nvcc and the binary linked. The
#      CUDA libraries come from the wheels; the driver's libcuda, which only a GPU machine has, is replaced at link
#      time by a stub that defines the driver API's symbols (what the CUDA toolkit's own lib/stubs/libcuda.so is
#      for). The binary loads the real libcuda.so.1 by that name on a GPU machine; the stub never ships;
#   3. `cargo check --release --features cuda --all-targets`: every CUDA path of the tests and benches
#      type-checked too (after the build, so the kernels are not compiled twice).
# Kernels are built for one compute capability (CUDA_COMPUTE_CAP, default 90 = H100) to keep CI short. The build
# goes to its own target directory (target/cuda), so that it never replaces the CPU binary in target/release
# (which `cargo run --release` would otherwise find up to date and run, needing a GPU driver).
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=.venv-cuda
CUDA_WHEELS=(nvidia-cuda-nvcc==13.5.37 nvidia-cuda-crt==13.5.37 nvidia-cuda-runtime==13.5.37
  nvidia-cuda-cccl==13.3.5.0.6 nvidia-cuda-nvrtc==13.5.37 nvidia-cublas==13.10.0.20 nvidia-curand==10.4.4.72)
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
echo "== CUDA 13 toolkit wheels into $VENV"
"$VENV/bin/pip" install --quiet --disable-pip-version-check "${CUDA_WHEELS[@]}"
CU=$("$VENV/bin/python" -c 'import nvidia, os; print(os.path.join(nvidia.__path__[0], "cu13"))')
export PATH="$CU/bin:$PATH" CUDA_ROOT="$CU" CUDA_PATH="$CU" CUDA_HOME="$CU"
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
# cudarc names toolkit versions it knows; 13.5 is newer than its table, and its API is CUDA 13.0's.
export CUDARC_CUDA_VERSION=13000
nvcc --version | tail -1

# Link-time names for the wheels' versioned libraries, and the driver stub.
LINK="$PWD/target/cuda-link"
rm -rf "$LINK" && mkdir -p "$LINK"
for lib in cudart cublas cublasLt curand nvrtc; do
  so=$(find "$CU/lib" -maxdepth 1 -name "lib$lib.so.*" | sort | head -1)
  [ -n "$so" ] || { echo "cuda-build: no lib$lib.so.* in $CU/lib" >&2; exit 1; }
  ln -s "$so" "$LINK/lib$lib.so"
done
# The driver API functions cudarc's bindings reference (cu* symbols of its driver module), as empty stubs.
CUDARC=$(cargo metadata --format-version 1 --locked --features cuda --filter-platform x86_64-unknown-linux-gnu \
  | "$VENV/bin/python" -c '
import json, sys, os
pkgs = json.load(sys.stdin)["packages"]
print(os.path.dirname(next(p["manifest_path"] for p in pkgs if p["name"] == "cudarc")))')
grep -hoE '\bpub unsafe fn cu[A-Z][A-Za-z0-9_]*\(' "$CUDARC/src/driver/sys/mod.rs" | sed -E 's/.* (cu[A-Za-z0-9_]+)\(/\1/' \
  | sort -u | awk '{ print "void " $1 "(void) {}" }' > "$LINK/cuda_stub.c"
echo "== libcuda stub: $(wc -l < "$LINK/cuda_stub.c") driver API symbols"
cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$LINK/libcuda.so" "$LINK/cuda_stub.c"

export RUSTFLAGS="${RUSTFLAGS:-} -L native=$LINK"
export CARGO_TARGET_DIR="$PWD/target/cuda"
echo "== cargo build --release --features cuda (compute capability $CUDA_COMPUTE_CAP)"
cargo build --locked --release --features cuda --bin seeq
readelf -d "$CARGO_TARGET_DIR/release/seeq" | grep -E 'NEEDED.*(libcuda|libcublas|libcudart|libcurand|libnvrtc)'
echo "== cargo check --release --features cuda --all-targets"
cargo check --locked --release --features cuda --all-targets
echo "cuda-build: ok"
