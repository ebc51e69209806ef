#!/usr/bin/env bash
# Rebuild src/kama/data/viewer/viewer.min.js (the offline 3D view of report.html) from
# src/kama/view/viewer.js: three.js, its GLTFLoader and OrbitControls bundled and minified by
# esbuild into one script. Versions pinned here; the packages go into a cache folder outside the
# repository (KAMA_NPM_BUILD, default ~/.cache/kama/npm-build).
set -euo pipefail
THREE_VERSION=0.187.0
ESBUILD_VERSION=0.28.2
here="$(cd "$(dirname "$0")/.." && pwd)"
cache="${KAMA_NPM_BUILD:-$HOME/.cache/kama/npm-build}"
mkdir -p "$cache"
if ! grep -q "\"version\": \"$THREE_VERSION\"" "$cache/node_modules/three/package.json" 2>/dev/null \
   || ! grep -q "\"version\": \"$ESBUILD_VERSION\"" "$cache/node_modules/esbuild/package.json" 2>/dev/null; then
  npm install --prefix "$cache" --no-audit --no-fund --no-save "three@$THREE_VERSION" "esbuild@$ESBUILD_VERSION"
fi
out="$here/src/kama/data/viewer"
mkdir -p "$out"
banner="/* kama report viewer; bundles three.js $THREE_VERSION (MIT licence, see LICENSE-three.txt beside this file) */"
NODE_PATH="$cache/node_modules" "$cache/node_modules/.bin/esbuild" "$here/src/kama/view/viewer.js" \
  --bundle --minify --format=iife --target=es2020 --legal-comments=none --banner:js="$banner" \
  --outfile="$out/viewer.min.js" --log-level=warning
cp "$cache/node_modules/three/LICENSE" "$out/LICENSE-three.txt"
ls -l "$out"
