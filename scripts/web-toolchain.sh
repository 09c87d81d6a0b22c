#!/usr/bin/env bash
# Installs what the browser build needs on a machine whose Rust toolchain has
# only the host's standard library:
#   - the standard library's source for this exact compiler (Debian's
#     `rust-src` from trixie-backports), linked where cargo's `-Zbuild-std`
#     looks for it, so std is built for wasm32-unknown-unknown from source;
#   - `wasm-bindgen-cli` at the version Cargo.lock pins, installed into a
#     cache folder beside the target folder (reused between runs).
# Prints the folder holding `wasm-bindgen` on its last line.
set -euo pipefail
cd "$(dirname "$0")/.."

cache="${KUBM_TOOLS_DIR:-$HOME/.cache/kubm/tools}"
sysroot="$(rustc --print sysroot)"
rustc_version="$(rustc --version | awk '{print $2}')"
src_link="$sysroot/lib/rustlib/src/rust"

have_src() { [ -f "$src_link/library/std/Cargo.toml" ]; }

if ! have_src; then
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  debian_src="$(ls -d /usr/src/rustc-"$rustc_version" 2>/dev/null || true)"
  if [ -z "$debian_src" ]; then
    command -v apt-get >/dev/null || { echo "no rust-src for rustc $rustc_version and no apt-get: link the standard library's source at $src_link" >&2; exit 1; }
    # The suite is added with the URIs and keyring of the machine's own
    # Debian sources, and pinned low so nothing else is upgraded from it.
    sources=/etc/apt/sources.list.d/debian.sources
    list=/etc/apt/sources.list.d/kubm-trixie-backports.sources
    if [ ! -f "$list" ]; then
      [ -f "$sources" ] || { echo "$sources not found: cannot derive the trixie-backports suite" >&2; exit 1; }
      uris="$(awk '/^URIs:/ && $2 ~ /\/debian\/?$/ {print $2; exit}' "$sources")"
      [ -n "$uris" ] || { echo "$sources has no URIs line ending in /debian" >&2; exit 1; }
      keyring=/usr/share/keyrings/debian-archive-keyring.gpg
      printf 'Types: deb\nURIs: %s\nSuites: trixie-backports\nComponents: main\nSigned-By: %s\n' "$uris" "$keyring" | $sudo tee "$list" >/dev/null
      printf 'Package: *\nPin: release n=trixie-backports\nPin-Priority: 1\n' | $sudo tee /etc/apt/preferences.d/kubm-trixie-backports >/dev/null
    fi
    $sudo apt-get update >/dev/null
    version="$(apt-cache madison rust-src | awk -v v="$rustc_version" '$3 ~ "^"v"\\+" {print $3; exit}')"
    [ -n "$version" ] || { echo "no rust-src $rustc_version in trixie-backports (apt-cache madison rust-src)" >&2; exit 1; }
    $sudo apt-get install -y --no-install-recommends "rust-src=$version" >/dev/null
    debian_src="$(ls -d /usr/src/rustc-"$rustc_version" 2>/dev/null || true)"
    [ -n "$debian_src" ] || { echo "rust-src $version installed but /usr/src/rustc-$rustc_version is missing" >&2; exit 1; }
  fi
  mkdir -p "$(dirname "$src_link")"
  ln -sfn "$debian_src" "$src_link"
  have_src || { echo "$src_link has no library/std (from $debian_src)" >&2; exit 1; }
fi

# wasm-bindgen-cli must match the wasm-bindgen crate the build links.
bindgen_version="$(awk '/^name = "wasm-bindgen"$/ {getline; gsub(/[" ]/, "", $0); sub(/^version=/, "", $0); print; exit}' web/Cargo.lock)"
[ -n "$bindgen_version" ] || { echo "web/Cargo.lock pins no wasm-bindgen" >&2; exit 1; }
bindgen="$cache/bin/wasm-bindgen"
if ! [ -x "$bindgen" ] || [ "$("$bindgen" --version | awk '{print $2}')" != "$bindgen_version" ]; then
  # A build of its own, so the main build's flags (clippy as the compiler) do not apply.
  env -u RUSTC_WORKSPACE_WRAPPER -u CLIPPY_ARGS CARGO_TARGET_DIR="$cache/build" \
    cargo install --quiet --root "$cache" wasm-bindgen-cli --version "=$bindgen_version"
fi
echo "$cache/bin"
