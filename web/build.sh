#!/usr/bin/env bash
# Builds the page's wasm module into web/pkg: the flashvla-web crate for wasm32, then wasm-bindgen's
# JS glue for ES modules (`--target web`; no bundler). Needs the wasm32 target (`rustup target add
# wasm32-unknown-unknown`) and wasm-bindgen-cli of the version Cargo.lock pins.
#
# usage: web/build.sh [PROFILE]   (default release; CI passes `test`, whose artefacts the
#                                  wasm-bindgen-test run just built, so nothing compiles twice)
set -euo pipefail
cd "$(dirname "$0")/.."
profile="${1:-release}"
cargo build -p flashvla-web --target wasm32-unknown-unknown --profile "$profile"
# Cargo's output directory for a profile: dev and test build into debug/.
case "$profile" in
    dev | test) dir=debug ;;
    *) dir="$profile" ;;
esac
wasm-bindgen --target web --no-typescript --out-dir web/pkg \
    "target/wasm32-unknown-unknown/$dir/flashvla_web.wasm"
echo "built web/pkg ($profile); serve the repository root on 127.0.0.1 and open /web/index.html"
