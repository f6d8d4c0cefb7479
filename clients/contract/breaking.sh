#!/usr/bin/env bash
# Fails when proto/ breaks the committed baseline (clients/contract/baseline, a copy of the proto as robots in
# the field know it): `buf breaking proto --against clients/contract/baseline`, with the rules of the root
# buf.yaml (FILE: no renamed, renumbered or retyped field, message, RPC or package; nothing deleted).
#
#   bash clients/contract/breaking.sh          # check the repository
#   bash clients/contract/breaking.sh DIR      # check DIR/proto (and DIR/buf.yaml) instead; the tests use it
#   bash clients/contract/breaking.sh --bump   # a breaking change made ON PURPOSE: baseline := proto/
#
# buf can exit 0 while it reports (warnings, deprecations), so any output at all is a failure too.
# buf comes from npm: tools/buf (pinned there, shared with tools/buf/lint.sh) when present, else the pin in
# clients/contract/package.json, installed with `npm ci` on first use.
set -euo pipefail
contract=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$contract/../.." && pwd)
baseline="$contract/baseline"

if [ "${1:-}" = "--bump" ]; then
  rm -rf "$baseline"
  mkdir -p "$baseline"
  cp -R "$repo/proto/." "$baseline/"
  echo "buf breaking: baseline bumped to proto/ ($(cd "$baseline" && find . -name '*.proto' | sort | tr '\n' ' '))"
  exit 0
fi
root=$(cd "${1:-$repo}" && pwd)

if [ -n "${BUF:-}" ]; then
  # An explicit buf binary (the tests use a stand-in that exits 0 yet prints).
  buf=$BUF
else
  pkg="$contract"
  [ -f "$repo/tools/buf/package.json" ] && pkg="$repo/tools/buf"
  pinned=$(node -p "require('$pkg/package.json').devDependencies['@bufbuild/buf']")
  buf="$pkg/node_modules/.bin/buf"
  if [ ! -x "$buf" ] || [ "$("$buf" --version 2>/dev/null)" != "$pinned" ]; then
    npm ci --prefix "$pkg" --no-audit --no-fund --loglevel=error >/dev/null
  fi
  if [ "$("$buf" --version)" != "$pinned" ]; then
    echo "buf breaking: $pkg installed buf $("$buf" --version), but $pinned is pinned" >&2
    exit 1
  fi
fi
installed=$("$buf" --version)
if [ -z "$(find "$baseline" -name '*.proto' 2>/dev/null)" ]; then
  echo "buf breaking: no baseline protos in $baseline" >&2
  exit 1
fi

status=0
out=$(cd "$root" && "$buf" breaking proto --against "$baseline" 2>&1) || status=$?
if [ "$status" -ne 0 ] || [ -n "$out" ]; then
  [ -n "$out" ] && printf '%s\n' "$out" >&2
  echo "buf breaking: FAILED (exit $status; any output counts as a failure)." >&2
  echo "If the break is intended, bump the baseline: bash clients/contract/breaking.sh --bump" >&2
  exit 1
fi
echo "buf breaking: no breaking change against clients/contract/baseline (buf $installed)"
