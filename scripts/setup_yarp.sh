#!/usr/bin/env bash
# The real YARP name server for the integration test (tests/test_yarp_real.py), into the cache once:
# PyPI's yarp-middleware wheel (3.5.1.dev316, the manylinux build for CPython 3.10: its programs do
# not depend on the Python version), checked by SHA-256, unpacked to <cache>/yarp/. Its yarpserver
# runs here; its yarpdev lists no device (the devices ship as static libraries, not linked in), so the
# control board side stays the project's fake (README "The live system"). Idempotent; non-fatal when
# the registry cannot be reached (the test then skips and says why).
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION=3.5.1.dev316
SHA=168a0a929ec9a5af38992bd3b75c7273811ca2cff1f89fbe304509c153c4eb93
CACHE="${ONESHOT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/oneshot}"
DEST="$CACHE/yarp"
[ -x "$DEST/yarp/bin/yarpserver" ] && exit 0
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
.venv/bin/python -m pip download -q --no-deps --only-binary :all: --python-version 3.10 \
  --platform manylinux_2_24_x86_64 "yarp-middleware==$VERSION" -d "$TMP"
WHEEL="$TMP/yarp_middleware-$VERSION-cp310-cp310-manylinux_2_24_x86_64.whl"
echo "$SHA  $WHEEL" | sha256sum -c --quiet
mkdir -p "$TMP/x"
.venv/bin/python -c "import sys, zipfile; zipfile.ZipFile(sys.argv[1]).extractall(sys.argv[2])" "$WHEEL" "$TMP/x"
chmod +x "$TMP/x/yarp/bin/"*
rm -rf "$DEST.part" && mkdir -p "$(dirname "$DEST")" && mv "$TMP/x" "$DEST.part" && mv "$DEST.part" "$DEST"
echo "$DEST/yarp/bin/yarpserver (yarp-middleware $VERSION)"
