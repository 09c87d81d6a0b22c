#!/usr/bin/env bash
# Builds the browser bundle (the viewer compiled to wasm32, its JavaScript
# glue and the page) into web/dist, which `kubm serve` serves. Installs the
# toolchain pieces first (scripts/web-toolchain.sh). The wasm build has a
# target folder of its own (std is built from source for it), cached like
# the main one.
set -euo pipefail
cd "$(dirname "$0")/.."

bin="$(./scripts/web-toolchain.sh | tail -1)"
export CARGO_TARGET_DIR="${KUBM_WEB_TARGET_DIR:-$HOME/.cache/kubm/web-target}"
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
# -Zbuild-std on a stable compiler.
export RUSTC_BOOTSTRAP=1
# Clippy's lints, warnings as errors, on the web crate's own code.
clippy_driver="$(rustc --print sysroot)/bin/clippy-driver"
if [ -x "$clippy_driver" ]; then
  export RUSTC_WORKSPACE_WRAPPER="$clippy_driver"
  export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
fi
(cd web && cargo fmt -- --check && cargo build --release --locked)

wasm="$CARGO_TARGET_DIR/wasm32-unknown-unknown/release/kubm_web.wasm"
tmp="$(mktemp -d web/.dist.XXXXXX)"
trap 'rm -rf "$tmp"' EXIT
"$bin/wasm-bindgen" --target web --no-typescript --out-dir "$tmp" "$wasm"
cp web/index.html "$tmp/"
rm -rf web/dist
mv "$tmp" web/dist
trap - EXIT
du -b web/dist/* | sed 's/^/web bundle: /'
