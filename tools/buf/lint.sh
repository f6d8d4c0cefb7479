#!/usr/bin/env bash
# Lints the protos with buf (rules in buf.yaml at the repo root). buf comes from npm, pinned exactly in
# tools/buf/package.json and tools/buf/package-lock.json; it is installed into tools/buf/node_modules
# (git-ignored) with `npm ci` unless the pinned version is already there.
#
# Fails when buf exits non-zero OR prints anything at all: a clean lint prints nothing, and buf can exit 0
# while still writing warnings (deprecated config keys, unused ignores, ...).
set -euo pipefail
cd "$(dirname "$0")/../.."

pinned=$(node -p 'require("./tools/buf/package.json").devDependencies["@bufbuild/buf"]')
buf=tools/buf/node_modules/.bin/buf
if [ ! -x "$buf" ] || [ "$("$buf" --version 2>/dev/null)" != "$pinned" ]; then
  npm ci --prefix tools/buf --no-audit --no-fund --loglevel=error >/dev/null
fi
installed=$("$buf" --version)
if [ "$installed" != "$pinned" ]; then
  echo "buf lint: tools/buf installed buf $installed, but $pinned is pinned" >&2
  exit 1
fi

status=0
out=$("$buf" lint 2>&1) || status=$?
if [ "$status" -ne 0 ] || [ -n "$out" ]; then
  [ -n "$out" ] && printf '%s\n' "$out" >&2
  echo "buf lint: FAILED (exit $status; any output counts as a failure)" >&2
  exit 1
fi
echo "buf lint: clean (buf $installed)"
