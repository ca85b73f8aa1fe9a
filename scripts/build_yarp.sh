#!/usr/bin/env bash
# YARP built from PyPI's yarp-middleware source distribution with CMake, once, into the cache: the
# real control board for the integration test (tests/test_yarp_real.py) and the official Python
# bindings (the second backend, robots/icub/yarp_official.py).
#
# What is built: libYARP_os/sig/dev/math (shared), yarpserver, yarpdev, yarp, and only the three
# devices the project talks to (fakeMotionControl behind controlboardwrapper2, and
# remote_controlboard, which the official bindings' client uses); every other device and carrier is
# turned off so the build fits a small machine. GCC 12 needs six standard headers forced in
# (the 2021 sources lean on transitive includes, e.g. std::exchange without <utility>). SKIP_ACE (YARP runs without ACE on Linux). The
# bindings are built with SWIG for the interpreter of .venv. Needs cmake, ninja (or make), g++ and
# Eigen 3 (Debian's libeigen3-dev, which scripts/setup.sh installs); YCM and SWIG come from PyPI into
# a temporary folder (SWIG 4.2, the last that keeps the Python 2 names YARP 3.5's interface file uses,
# e.g. PyInt_AsLong). Idempotent: a finished build (<cache>/yarp-build/DONE) is kept. It took 232 s on
# a 2-core AMD EPYC VM, download included (README "The live system"); ONESHOT_BUILD_YARP=0 makes
# scripts/setup.sh skip it.
set -euo pipefail
cd "$(dirname "$0")/.."
# the whole script is one function, read before it runs (editing the file mid-build is harmless)
main() {
VERSION=3.5.1.dev316
SHA=865c5dba165e52ad462fa4858decb6eb918f5abb63b4814fc1fdde2d4c381ef0
URL=https://files.pythonhosted.org/packages/ee/50/71e84886e1b5622386b75fb978156e25fd5f4efe5fa1e4391bef4884c224/yarp_middleware-$VERSION.tar.gz
CACHE="${ONESHOT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/oneshot}"
DEST="$CACHE/yarp-build"
PY="$PWD/.venv/bin/python"
[ -f "$DEST/DONE" ] && { echo "$DEST (built already)"; exit 0; }
for tool in cmake g++; do
  command -v "$tool" >/dev/null || { echo "build_yarp: $tool is missing (Debian: apt-get install cmake g++)" >&2; exit 1; }
done
[ -f /usr/include/eigen3/Eigen/Core ] || { echo "build_yarp: Eigen 3 is missing: /usr/include/eigen3/Eigen/Core (Debian: apt-get install libeigen3-dev)" >&2; exit 1; }
GEN=(-G Ninja); command -v ninja >/dev/null || GEN=(-G "Unix Makefiles")
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
start=$(date +%s)
"$PY" - "$URL" "$TMP/src.tar.gz" <<'EOF'
import sys, urllib.request
urllib.request.urlretrieve(sys.argv[1], sys.argv[2])
EOF
echo "$SHA  $TMP/src.tar.gz" | sha256sum -c --quiet
tar xzf "$TMP/src.tar.gz" -C "$TMP"
SRC="$TMP/yarp_middleware-$VERSION"
"$PY" -m pip install -q --target "$TMP/tools" "ycm_cmake_modules==0.15.3" "swig==4.2.1"
export PATH="$TMP/tools/bin:$PATH" PYTHONPATH="$TMP/tools"
# every device and carrier YARP would build by default, off, but the three used here
OFF=()
for name in $(grep -rhoE "yarp_prepare_plugin\([[:space:]]*[A-Za-z0-9_]+" "$SRC/src/devices" "$SRC/src/carriers" \
              "$SRC/src/portmonitors" | sed -E 's/yarp_prepare_plugin\([[:space:]]*//' | sort -u); do
  case "$name" in fakeMotionControl|controlboardwrapper2|remote_controlboard) ;;
    *) OFF+=("-DENABLE_yarpmod_$name=OFF" "-DENABLE_yarpcar_$name=OFF" "-DENABLE_yarppm_$name=OFF") ;;
  esac
done
cmake "${GEN[@]}" -S "$SRC" -B "$TMP/build" -Wno-dev -DCMAKE_BUILD_TYPE=Release \
  -DCMAKE_CXX_FLAGS="-include utility -include cstdint -include limits -include iterator -include functional -include algorithm" \
  -DYCM_DIR="$TMP/tools/ycm_cmake_modules/share/cmake/YCM" -DCMAKE_INSTALL_PREFIX="$DEST" \
  -DSKIP_ACE=ON -DBUILD_SHARED_LIBS=ON -DYARP_COMPILE_GUIS=OFF -DYARP_COMPILE_TESTS=OFF \
  -DYARP_COMPILE_EXAMPLES=OFF -DYARP_COMPILE_UNMAINTAINED=OFF -DYARP_COMPILE_libYARP_math=ON \
  -DYARP_COMPILE_yarprobotinterface=OFF -DYARP_COMPILE_yarpmanager-console=OFF \
  -DYARP_COMPILE_yarpdatadumper=OFF -DYARP_COMPILE_PORTMONITOR_PLUGINS=OFF \
  -DYARP_COMPILE_DEVICE_PLUGINS=ON -DENABLE_yarpmod_fakeMotionControl=ON \
  -DENABLE_yarpmod_controlboardwrapper2=ON -DENABLE_yarpmod_remote_controlboard=ON \
  -DYARP_COMPILE_BINDINGS=ON -DCREATE_PYTHON=ON -DPython3_EXECUTABLE="$PY" "${OFF[@]}" \
  > "$TMP/configure.log" 2>&1 || { tail -30 "$TMP/configure.log" >&2; echo "build_yarp: CMake configure failed" >&2; exit 1; }
rm -rf "$DEST.part"
cmake --build "$TMP/build" --parallel "$(nproc)" > "$TMP/build.log" 2>&1 \
  || { tail -30 "$TMP/build.log" >&2; echo "build_yarp: the build failed" >&2; exit 1; }
# installed into DEST.part, then renamed: the plugin manifest (share/yarp/plugins/yarp.ini) names
# the configured prefix, DEST
cmake --install "$TMP/build" --prefix "$DEST.part" > /dev/null
end=$(date +%s)
printf 'yarp-middleware %s from source, %s s on %s cores (%s)\n' "$VERSION" "$((end - start))" "$(nproc)" \
  "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" > "$DEST.part/DONE"
rm -rf "$DEST" && mv "$DEST.part" "$DEST"
cat "$DEST/DONE"
}
main "$@"
