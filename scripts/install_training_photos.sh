#!/usr/bin/env bash
# The photographs for homography pre-training: Debian's desktop wallpaper collections, installed,
# and the photos listed in scripts/training_photos.txt, taken from other Debian packages without
# installing those (into /usr/local/share/mambaglue-loc/photos, which configs/train/gpu_sift.yaml
# trains on). Only training needs them; the tests and the default pipeline do not.
set -euo pipefail
packages=(gnome-backgrounds mate-backgrounds plasma-workspace-wallpapers ukui-wallpapers lomiri-wallpapers)
extra_dir=/usr/local/share/mambaglue-loc/photos
list="$(cd "$(dirname "$0")" && pwd)/training_photos.txt"
sudo_cmd=""
[ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
$sudo_cmd apt-get update
DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y --no-install-recommends "${packages[@]}"

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
chmod 777 "$work"  # apt-get download fetches as the _apt user
mapfile -t extra_packages < <(grep -v '^#' "$list" | cut -d' ' -f1 | sort -u)
(cd "$work" && apt-get download "${extra_packages[@]}")
for deb in "$work"/*.deb; do dpkg-deb -x "$deb" "$work/root"; done
$sudo_cmd mkdir -p "$extra_dir"
grep -v '^#' "$list" | while read -r package path; do
  [ -f "$work/root$path" ] || { echo "$path is not in the package $package" >&2; exit 1; }
  $sudo_cmd cp "$work/root$path" "$extra_dir/$package--$(basename "$path")"
done
find /usr/share/backgrounds /usr/share/wallpapers "$extra_dir" -type f \( -iname '*.jpg' -o -iname '*.jpeg' -o -iname '*.png' \) | wc -l
