#!/usr/bin/env bash
# Installs what the tests need (Python MCAP packages and the rerun CLI, grpcio
# for the Python bridges, MuJoCo and gymnasium-robotics for the Adroit bridge,
# datasets/pandas/pyarrow for LeRobot datasets, jsonschema for the layout
# schema, ray for the sweep's Ray driver;
# Debian's ffmpeg, Mesa's software Vulkan and OpenGL, Xvfb and Chromium;
# playwright-core from npm; the browser bundle's toolchain), builds the
# browser bundle,
# then runs every check: formatting, clippy's lints with warnings as errors, and
# all tests (unit, integration, the viewer driven by egui_kittest, and the
# interoperability checks against the official Python MCAP reader and writer,
# the rerun CLI and ffprobe).
set -euo pipefail
cd "$(dirname "$0")"

# Builds are shared between runs through a target folder outside the clone;
# set CARGO_TARGET_DIR to build somewhere else (an empty folder builds from scratch).
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/kubm/target}"
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"

echo "== python packages for the interop tests"
pip_install() {
  python3 -m pip install --quiet --disable-pip-version-check --root-user-action=ignore "$@"
}
# A distribution's own python may refuse user installs (PEP 668); the packages
# are only needed by these tests, so install them for it anyway.
requirements=(-r tests/interop/requirements.txt -r bridges/python/requirements.txt -r bridges/adroit/requirements.txt)
pip_install "${requirements[@]}" 2>/dev/null ||
  pip_install --break-system-packages "${requirements[@]}"

echo "== system packages: ffmpeg (video export, ffprobe), Mesa's software Vulkan (the rendered snapshot test), Xvfb and Mesa's OpenGL (kubm view --screenshot), Chromium (the browser test)"
missing=()
command -v ffmpeg >/dev/null && command -v ffprobe >/dev/null || missing+=(ffmpeg)
if command -v dpkg-query >/dev/null; then
  for pkg in mesa-vulkan-drivers libvulkan1 xvfb xauth libgl1-mesa-dri chromium; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
  done
fi
if [ "${#missing[@]}" -gt 0 ]; then
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  if command -v apt-get >/dev/null; then
    $sudo apt-get install -y --no-install-recommends "${missing[@]}" >/dev/null ||
      { $sudo apt-get update >/dev/null && $sudo apt-get install -y --no-install-recommends "${missing[@]}" >/dev/null; }
  else
    echo "missing ${missing[*]} and there is no apt-get: install them, then run again" >&2
    exit 1
  fi
fi

echo "== rustfmt"
rustup component add rustfmt clippy >/dev/null 2>&1 || true
cargo fmt --all -- --check

# Clippy runs as the compiler of kubm's own targets while they build for the
# tests (what `cargo clippy` does, without its separate check build of every
# dependency): one build, linted with warnings as errors, then tested.
clippy_driver="$(rustc --print sysroot)/bin/clippy-driver"
[ -x "$clippy_driver" ] || { echo "clippy-driver not found at $clippy_driver (rustup component add clippy)" >&2; exit 1; }
export RUSTC_WORKSPACE_WRAPPER="$clippy_driver"
export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"

echo "== build every target with clippy's lints (-D warnings)"
cargo test --release --locked --all-targets --no-run

echo "== the browser bundle (wasm32; installs the standard library's source and wasm-bindgen-cli once)"
./scripts/web-build.sh

echo "== playwright-core for the browser test (drives Debian's chromium)"
command -v node >/dev/null || { echo "node not found: the browser test runs playwright-core on Node.js" >&2; exit 1; }
npm ci --prefix tests/web --no-audit --no-fund --loglevel=error >/dev/null

echo "== tests"
cargo test --release --locked
