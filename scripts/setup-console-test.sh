#!/usr/bin/env bash
# What the console's browser test (tests/e2e/console.rs) needs: Debian's Chromium (apt; never a
# downloaded browser) and playwright-core from the npm registry, as pinned by
# tests/console/package-lock.json. Idempotent; scripts/test.sh runs it.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v chromium >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ]; then
        apt-get install -y chromium >/dev/null 2>&1 ||
            { apt-get update >/dev/null && apt-get install -y chromium >/dev/null; }
    else
        echo "setup-console-test: chromium is missing; install Debian's package (apt-get install chromium)" >&2
        exit 1
    fi
fi
if [ ! -d tests/console/node_modules/playwright-core ]; then
    (cd tests/console && npm ci --no-audit --no-fund --loglevel=error >/dev/null)
fi
