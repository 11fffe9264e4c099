#!/usr/bin/env bash
# Regenerate the figures of docs/examples.md from the example scenarios.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
for name in clay_flat semicircle_square disk_two_instruments block_wedge_stick box_clay_3d; do
  rheojax simulate "examples/$name.toml" --out "$tmp/$name" > /dev/null
  cp "$tmp/$name/simulation.png" "docs/figures/$name.png"
done
