#!/usr/bin/env bash
# Installs what the tests need (Python MCAP packages; Debian's ffmpeg), then runs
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
pip_install -r tests/interop/requirements.txt 2>/dev/null ||
  pip_install --break-system-packages -r tests/interop/requirements.txt

echo "== system packages for the export tests (ffmpeg: encoding and ffprobe)"
if ! command -v ffmpeg >/dev/null || ! command -v ffprobe >/dev/null; then
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  if command -v apt-get >/dev/null; then
    $sudo apt-get install -y --no-install-recommends ffmpeg >/dev/null ||
      { $sudo apt-get update >/dev/null && $sudo apt-get install -y --no-install-recommends ffmpeg >/dev/null; }
  else
    echo "ffmpeg is missing and there is no apt-get: install ffmpeg, then run again" >&2
    exit 1
  fi
fi

echo "== rustfmt and clippy"
rustup component add rustfmt clippy >/dev/null 2>&1 || true
cargo fmt --all -- --check
cargo clippy --release --all-targets --locked -- -D warnings

echo "== tests"
cargo test --release --locked
