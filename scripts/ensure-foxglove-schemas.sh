#!/usr/bin/env bash
# Foxglove's published JSON schemas (npm @foxglove/schemas, pinned in package-lock.json) for
# tests/test_foxglove.py: installed into tests/foxglove_schemas/node_modules (git-ignored) and
# dumped to tests/foxglove_schemas/schemas.json, one JSON schema per Foxglove message type.
set -euo pipefail
cd "$(dirname "$0")/../tests/foxglove_schemas"
if [ ! -f node_modules/@foxglove/schemas/package.json ]; then
  if ! command -v npm >/dev/null; then
    if [ "$(id -u)" = "0" ]; then
      apt-get update -q >/dev/null
      DEBIAN_FRONTEND=noninteractive apt-get install -y -q nodejs npm >/dev/null
    else
      echo "npm is missing: run 'sudo apt-get install -y nodejs npm'" >&2
      exit 1
    fi
  fi
  npm ci --no-audit --no-fund --silent >/dev/null
fi
if [ ! -f schemas.json ] || [ package-lock.json -nt schemas.json ]; then
  node -e 'process.stdout.write(JSON.stringify(require("@foxglove/schemas/jsonschema")))' \
    > schemas.json.tmp
  mv schemas.json.tmp schemas.json
fi
