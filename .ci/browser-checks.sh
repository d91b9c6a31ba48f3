#!/usr/bin/env bash
# Browser check of the dashboard: installs Debian's chromium if it is
# missing, then runs tests/dashboard_browser.rs, which must not skip here.
# The test drives headless Chromium over the DevTools protocol, submits a
# scene through the form, waits for the live preview and the 100 % bar,
# and saves a screenshot under target/ (the README's picture is refreshed
# on purpose: PORTALFARM_SCREENSHOT=src/farm/dashboard/screenshot.png).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v chromium >/dev/null 2>&1; then
  echo "== installing chromium"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null
fi
chromium --version || true

echo "== dashboard in headless chromium"
PORTALFARM_REQUIRE_BROWSER=1 timeout 900 \
  cargo test --locked --test dashboard_browser -- --nocapture
