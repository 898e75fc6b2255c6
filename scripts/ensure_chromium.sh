#!/usr/bin/env bash
# Make sure Debian's headless-capable Chromium is installed at /usr/bin/chromium (idempotent).
#
# Exit status: 0 when /usr/bin/chromium is usable; 2 when it is missing and cannot be installed
# here (not root, or no apt-get); 1 when an install was attempted and failed.
# The browser tests call this script and skip (or, with CI=true, fail) on a non-zero status.
set -uo pipefail

CHROMIUM="${CHROMIUM:-/usr/bin/chromium}"
LOCK="${TMPDIR:-/tmp}/fabloop-ensure-chromium.lock"

usable() { [ -x "$CHROMIUM" ] && "$CHROMIUM" --version >/dev/null 2>&1; }

if usable; then
    exit 0
fi
if [ "$(id -u)" != "0" ]; then
    echo "ensure_chromium: $CHROMIUM missing and not root; install it with: apt-get install -y chromium" >&2
    exit 2
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "ensure_chromium: $CHROMIUM missing and apt-get is not available" >&2
    exit 2
fi

# One installer at a time (several test sessions may call this concurrently).
exec 9>"$LOCK"
if command -v flock >/dev/null 2>&1; then
    flock 9
fi
if usable; then
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
if ! apt-get install -y --no-install-recommends chromium >&2; then
    apt-get update >&2 && apt-get install -y --no-install-recommends chromium >&2 || {
        echo "ensure_chromium: apt-get install chromium failed" >&2
        exit 1
    }
fi
if usable; then
    exit 0
fi
echo "ensure_chromium: chromium installed but $CHROMIUM --version fails" >&2
exit 1
