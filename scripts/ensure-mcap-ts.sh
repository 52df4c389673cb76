#!/usr/bin/env bash
# tests/test_mcap_ts.py reads testudo's MCAP files with the reference TypeScript readers
# (@mcap/core, @mcap/nodejs, @mcap/support: what Foxglove and Lichtblick use), pinned by
# tests/mcap_ts/package-lock.json. Installs node and npm when missing (CI runs as root), then
# `npm ci` into tests/mcap_ts/node_modules (ignored by git) unless it matches the lock already.
set -euo pipefail
cd "$(dirname "$0")/../tests/mcap_ts"
if ! command -v node >/dev/null || ! command -v npm >/dev/null; then
  if [ "$(id -u)" = "0" ]; then
    apt-get update -q >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q nodejs npm >/dev/null
  else
    echo "node and npm are missing: run 'sudo apt-get install -y nodejs npm'" >&2
    exit 1
  fi
fi
# npm ci writes node_modules/.package-lock.json; the copy below says which lock it installed.
if [ -f node_modules/.installed-lock ] && cmp -s package-lock.json node_modules/.installed-lock; then
  exit 0
fi
npm ci --no-audit --no-fund --loglevel=error >/dev/null
cp package-lock.json node_modules/.installed-lock
