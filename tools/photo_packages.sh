#!/usr/bin/env bash
# More photographs for the synthetic textures (issue 14, item 3): Debian's wallpaper packages, installed on demand
# (never by `make`; only corpus generation with `--photos` reads them). Prints the folders to pass:
#   python -m ivf.data.corpus ... $(bash tools/photo_packages.sh)
# mate-backgrounds: 12 nature photographs, GPL-2+ (its /usr/share/doc/mate-backgrounds/copyright);
# plasma-workspace-wallpapers: KDE's wallpapers, photographs and artwork, LGPL-3 or CC-BY-SA-4.0 each (its
# metadata.json files). After ivf.data.textures drops duplicate and resized copies: 12 + 48 images.
set -euo pipefail
packages=(mate-backgrounds plasma-workspace-wallpapers)
folders=(/usr/share/backgrounds/mate/nature /usr/share/wallpapers)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
source "$(dirname "$0")/apt_install.sh"
if [ ${#missing[@]} -gt 0 ] && ! apt_install "photographs for synthetic textures, about 140 MB" "${missing[@]}"; then
  echo "error: could not install ${missing[*]} (apt-get missing or failed): install them, or pass your own" \
    "--photos folders" >&2
  exit 1
fi
for f in "${folders[@]}"; do printf -- '--photos %s ' "$f"; done
echo
