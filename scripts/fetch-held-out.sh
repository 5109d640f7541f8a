#!/usr/bin/env bash
# Fetch the ten held-out photographs (never trained on, never evaluation data) that
# `examples/synth_probe HELD10 ...` draws its synthetic check pairs from: ten of the
# Debian package plasma-workspace-wallpapers, the 1920x1080 file of each or, where it has
# none, its largest (Photos::load_dir scales them to 800 px). Usage: fetch-held-out.sh DIR
set -euo pipefail
dir="${1:?usage: fetch-held-out.sh DIR}"
mkdir -p "$dir"
dir="$(cd "$dir" && pwd)"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
cd "$tmp"
apt-get download plasma-workspace-wallpapers >/dev/null 2>&1 || { apt-get update -qq >/dev/null && apt-get download plasma-workspace-wallpapers >/dev/null; }
dpkg -x plasma-workspace-wallpapers_*.deb x
for n in Autumn BytheWater ColdRipple ColorfulCups EveningGlow FallenLeaf Grey OneStandsOut Path SafeLanding; do
    d="x/usr/share/wallpapers/$n/contents/images"
    f="$d/1920x1080.jpg"
    [ -f "$f" ] || f="$d/$(ls "$d" | awk -Fx '{print $1 * $2, $0}' | sort -n | tail -1 | cut -d' ' -f2)"
    cp "$f" "$dir/$n.jpg"
done
ls "$dir" | wc -l | xargs echo "held-out photographs:"
