#!/usr/bin/env bash
# Fetch free photo collections from Debian packages for training (never the evaluation
# data): gnome-backgrounds, mate-backgrounds, ukui-wallpapers. Usage: fetch-photos.sh DIR
set -euo pipefail
dir="${1:?usage: fetch-photos.sh DIR}"
mkdir -p "$dir"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
cd "$tmp"
apt-get download gnome-backgrounds mate-backgrounds ukui-wallpapers >/dev/null 2>&1 || {
    apt-get update -qq >/dev/null && apt-get download gnome-backgrounds mate-backgrounds ukui-wallpapers >/dev/null
}
for deb in *.deb; do
    dpkg -x "$deb" "$dir/${deb%%_*}"
done
find "$dir" -type f \( -iname '*.jpg' -o -iname '*.jpeg' -o -iname '*.png' -o -iname '*.webp' \) | wc -l | xargs echo "photographs:"
