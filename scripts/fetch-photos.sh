#!/usr/bin/env bash
# Fetch free photo collections from Debian packages for training (never the evaluation
# data): gnome-backgrounds, mate-backgrounds, ukui-wallpapers, the Ubuntu photographs of
# lomiri-wallpapers-16.04/-20.04, xplanet's earth maps and scikit-image's sample photos
# (without its motorcycle stereo pair, an evaluation pair). Usage: fetch-photos.sh DIR
set -euo pipefail
dir="${1:?usage: fetch-photos.sh DIR}"
mkdir -p "$dir"
dir="$(cd "$dir" && pwd)"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
cd "$tmp"
pkgs="gnome-backgrounds mate-backgrounds ukui-wallpapers lomiri-wallpapers-16.04 lomiri-wallpapers-20.04 xplanet-images python3-skimage"
# shellcheck disable=SC2086
apt-get download $pkgs >/dev/null 2>&1 || { apt-get update -qq >/dev/null && apt-get download $pkgs >/dev/null; }
for deb in *.deb; do
    name="${deb%%_*}"
    if [ "$name" = python3-skimage ]; then
        dpkg -x "$deb" x
        mkdir -p "$dir/skimage"
        for f in astronaut brick camera cell chelsea coffee color grass gravel hubble_deep_field ihc moon retina rocket; do
            cp x/usr/lib/python3/dist-packages/skimage/data/"$f".* "$dir/skimage/"
        done
    else
        dpkg -x "$deb" "$dir/$name"
    fi
done
find "$dir" -type f \( -iname '*.jpg' -o -iname '*.jpeg' -o -iname '*.png' -o -iname '*.webp' \) | wc -l | xargs echo "photographs:"
