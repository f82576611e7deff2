#!/usr/bin/env bash
# Headless Chromium for the HTML report's browser test (tests/report/test_html.py).
# Installs Debian's chromium when it is missing and apt can be used; otherwise says so
# and leaves the test to skip with that reason.
set -uo pipefail
if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing chromium for the report's browser test..."
    if DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/tmp/mvgnerf-chromium-install.log 2>&1 \
        || { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >>/tmp/mvgnerf-chromium-install.log 2>&1; }; then
        exit 0
    fi
    echo "warning: could not install chromium (see /tmp/mvgnerf-chromium-install.log); the browser test will skip" >&2
else
    echo "warning: chromium is not installed and apt-get is not usable here; the browser test will skip" >&2
fi
exit 0
