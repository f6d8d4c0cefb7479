#!/usr/bin/env bash
# Fails when a module imports a layer above it (ARCHITECTURE.md): model < preprocess < load < engine < push <
# server; train beside server (neither imports the other); sim beside server, above train; cli on top.
# Checks `crate::<layer>` paths in src/.
set -euo pipefail
cd "$(dirname "$0")/.."
status=0
check() { # check DIR FORBIDDEN-LAYERS-REGEX
  local hits
  hits=$(grep -rnE "crate::($2)\b" "src/$1" || true)
  if [ -n "$hits" ]; then
    echo "check-layers: src/$1 must not import crate::{$2}:" >&2
    echo "$hits" | sed 's/^/    /' >&2
    status=1
  fi
}
check model "preprocess|load|engine|push|server|train|cli"
check preprocess "load|engine|push|server|train|cli"
check load.rs "engine|push|server|train|cli"
check engine "push|server|train|cli"
check push "server|train|cli"
check server "train|cli"
check train "server|sim|cli"
check sim "server|cli"
[ "$status" = 0 ] && echo "check-layers: ok"
exit "$status"
