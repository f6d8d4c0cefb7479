#!/usr/bin/env bash
# The whole test suite, as CI runs it: formatting, lints, every Rust test, and the Python tools' tests
# (which drive the freshly built `seeq` binary). Installs the Python test dependencies into .venv-test.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v cargo >/dev/null 2>&1 && [ -f "$HOME/.cargo/env" ]; then
  # shellcheck disable=SC1091
  . "$HOME/.cargo/env"
fi

# System tools the tests drive: strace (the checkpoint store's durability test traces the server's fsyncs and
# renames) and ffmpeg (training reads LeRobot video cameras, AV1 and H.264, through it).
missing=()
command -v strace >/dev/null 2>&1 || missing+=(strace)
command -v ffmpeg >/dev/null 2>&1 || missing+=(ffmpeg)
if [ ${#missing[@]} -gt 0 ]; then
  echo "== installing ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== layers import only downward"
bash tools/check-layers.sh
echo "== cargo clippy (as shipped, and with the test build's fail points)"
cargo clippy --workspace --all-targets --locked -- -D warnings
cargo clippy --workspace --all-targets --locked --features failpoints -- -D warnings
echo "== cargo test (with fail points: fault-injection tests drive a real server)"
cargo test --workspace --all-targets --locked --features failpoints

echo "== python tools tests"
if [ ! -x .venv-test/bin/python ]; then
  python3 -m venv .venv-test
fi
.venv-test/bin/pip install --quiet --disable-pip-version-check -r tools/requirements-test.txt
SEEQ_BIN="$PWD/target/debug/seeq" .venv-test/bin/python -m pytest -q tools/tests

echo "== buf lint"
bash tools/buf/lint.sh
echo "== Kubernetes manifests (schemas, cross-checks with config/seeq.toml)"
bash deploy/validate.sh
echo "== docker files (no engine: structure and COPY sources)"
bash docker/check.sh
echo "== clients: buf breaking, Python client, steering proxy, contract tests"
SEEQ_BIN="$PWD/target/debug/seeq" bash clients/test.sh
