#!/usr/bin/env bash
# The one system package a test needs, installed with apt when missing and usable:
# chromium, for the HTML report's browser test (tests/report/test_html.py). A user does not
# need it to run mvgnerf, so only CI installs it; elsewhere that test skips and says why.
# Nothing else is installed: the suite must pass on a machine with no other system library
# (no libusb, which Open3D's wheel links; the test extra's libusb-package brings its own).
set -uo pipefail
need=()
command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || need+=(chromium)
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing ${need[*]} for the tests..."
    log=/tmp/mvgnerf-system-packages.log
    if DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${need[@]}" >"$log" 2>&1 \
        || { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${need[@]}" >>"$log" 2>&1; }; then
        exit 0
    fi
    echo "warning: could not install ${need[*]} (see $log); the tests that need them will skip" >&2
else
    echo "warning: ${need[*]} not installed and apt-get is not usable here; the tests that need them will skip" >&2
fi
exit 0
