#!/usr/bin/env bash
# The clients' checks, as CI runs them: buf breaking against the committed baseline, then the Python
# client's tests (stub freshness, CriticClient, golden pairs, status codes, SteeredPolicy, seeq-steer-proxy
# with the real openpi-client) and the contract tests, against the `seeq` binary ($SEEQ_BIN, default
# target/debug/seeq: build it first). The Rust client's tests run with `cargo test -p seeq-client`.
set -euo pipefail
cd "$(dirname "$0")"

echo "== buf breaking"
bash contract/breaking.sh

echo "== python client tests"
if [ ! -x python/.venv/bin/python ]; then
  python3 -m venv python/.venv
fi
python/.venv/bin/pip install --quiet --disable-pip-version-check -r python/requirements-test.txt
# A real (non-editable) install, as a user would do it: the tests use the installed package and its script.
python/.venv/bin/pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation --force-reinstall ./python
SEEQ_BIN="${SEEQ_BIN:-$PWD/../target/debug/seeq}" python/.venv/bin/python -m pytest -q
