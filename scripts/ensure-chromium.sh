#!/usr/bin/env bash
# The browser tests drive Debian's chromium; install it when missing (CI runs as root).
set -euo pipefail
if [ -x /usr/bin/chromium ]; then exit 0; fi
if [ "$(id -u)" = "0" ]; then
  apt-get update -q >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null
else
  echo "chromium is missing: run 'sudo apt-get install -y chromium'" >&2
  exit 1
fi
