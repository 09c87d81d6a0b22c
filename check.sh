#!/usr/bin/env bash
# Installs what the tests need (Python MCAP packages and the rerun CLI, grpcio
# for the Python example bridge; Debian's
# ffmpeg and Mesa's software Vulkan), then runs
# every check: formatting, clippy with warnings as errors, and all tests (unit,
# integration, the viewer driven by egui_kittest, and the interoperability checks
# against the official Python MCAP reader and writer and ffprobe).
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
requirements=(-r tests/interop/requirements.txt -r examples/bridge_python/requirements.txt)
pip_install "${requirements[@]}" 2>/dev/null ||
  pip_install --break-system-packages "${requirements[@]}"

echo "== system packages: ffmpeg (video export, ffprobe), Mesa's software Vulkan (the rendered snapshot test)"
missing=()
command -v ffmpeg >/dev/null && command -v ffprobe >/dev/null || missing+=(ffmpeg)
if command -v dpkg-query >/dev/null; then
  for pkg in mesa-vulkan-drivers libvulkan1; do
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

echo "== rustfmt and clippy"
rustup component add rustfmt clippy >/dev/null 2>&1 || true
cargo fmt --all -- --check
cargo clippy --release --all-targets --locked -- -D warnings

echo "== tests"
cargo test --release --locked
