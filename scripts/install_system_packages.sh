#!/usr/bin/env bash
# System packages some tests need, installed with apt when missing and usable:
# - chromium: the HTML report's browser test (tests/report/test_html.py);
# - libusb-1.0-0: Open3D's wheel links it (the tsdf extra, `mvgnerf mesh --from renders`).
# Otherwise says so and leaves those tests to skip with that reason.
set -uo pipefail
need=()
command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || need+=(chromium)
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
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
