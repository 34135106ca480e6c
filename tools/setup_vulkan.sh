#!/usr/bin/env bash
# Mesa 25's lavapipe (a CPU Vulkan driver) into a project-local folder, for SAPIEN / ManiSkill3.
#
# Debian bookworm's own lavapipe (Mesa 22) is too old for SAPIEN 3 ("failed to find a
# rendering device"); bookworm-backports carries Mesa 25. Nothing system-wide changes: the
# packages are downloaded with a private apt configuration and unpacked with dpkg-deb -x into
# DEST, and cdp.envs.vulkan points the Vulkan loader at DEST/icd.json when SAPIEN is imported.
#
#   bash tools/setup_vulkan.sh [DEST]      # default: <repo>/.gl
set -euo pipefail
HERE="$(cd "$(dirname "$0")/.." && pwd)"
DEST="$(mkdir -p "${1:-$HERE/.gl}" && cd "${1:-$HERE/.gl}" && pwd)"
if [[ -f "$DEST/icd.json" && -f "$DEST/.complete" ]]; then
    echo "vulkan: lavapipe already set up in $DEST"; exit 0
fi
command -v apt-get >/dev/null || { echo "vulkan: apt-get not found (this script needs a Debian/Ubuntu host)" >&2; exit 1; }

WORK="$(mktemp -d)"; trap 'rm -rf "$WORK"' EXIT
mkdir -p "$WORK/lists/partial" "$WORK/archives/partial" "$WORK/etc/sources.list.d" "$WORK/debs"
# The machine's own Debian source, with the backports suite added (first stanza copied).
SRC=/etc/apt/sources.list.d/debian.sources
if [[ -f "$SRC" ]]; then
    awk 'BEGIN{RS="";ORS="\n\n"} NR==1{print; gsub(/Suites:[^\n]*/, "Suites: bookworm-backports"); print; exit}' "$SRC" \
        > "$WORK/etc/sources.list.d/debian.sources"
else
    grep -h '^deb ' /etc/apt/sources.list | head -1 > "$WORK/etc/sources.list"
    sed -E 's/ (bookworm)( |$)/ \1-backports\2/' "$WORK/etc/sources.list" >> "$WORK/etc/sources.list"
fi
APT=(-o "Dir::Etc::sourcelist=/dev/null" -o "Dir::Etc::sourceparts=$WORK/etc/sources.list.d"
     -o "Dir::State::Lists=$WORK/lists" -o "Dir::Cache::archives=$WORK/archives"
     -o "Debug::NoLocking=1" -o "APT::Sandbox::User=root")
[[ -f "$WORK/etc/sources.list" ]] && APT+=(-o "Dir::Etc::sourcelist=$WORK/etc/sources.list")
echo "vulkan: reading the package lists (bookworm + bookworm-backports)"
apt-get "${APT[@]}" -qq update
cd "$WORK/debs"
# The loader (libvulkan1) comes from bookworm; lavapipe and the libdrm it links from backports.
apt-get "${APT[@]}" -qq download libvulkan1
apt-get "${APT[@]}" -qq -t bookworm-backports download mesa-vulkan-drivers libdrm2 libdrm-amdgpu1
# Whatever else lavapipe links that the system lacks (e.g. a newer LLVM) comes from backports too.
for deb in *.deb; do dpkg-deb -x "$deb" "$DEST/root"; done
LIB="$DEST/root/usr/lib/x86_64-linux-gnu"
LVP="$LIB/libvulkan_lvp.so"
[[ -f "$LVP" ]] || { echo "vulkan: libvulkan_lvp.so missing from mesa-vulkan-drivers" >&2; exit 1; }
for _ in 1 2 3; do
    missing=$(LD_LIBRARY_PATH="$LIB" ldd "$LVP" | awk '/not found/{print $1}')
    [[ -z "$missing" ]] && break
    for so in $missing; do
        pkg=$(apt-cache "${APT[@]}" search --names-only "^lib$(echo "$so" | sed -E 's/^lib//; s/\.so.*//; s/[-_.]//g')" 2>/dev/null | head -1 | cut -d' ' -f1)
        [[ -n "$pkg" ]] || { echo "vulkan: cannot find a package for $so" >&2; exit 1; }
        echo "vulkan: $so from $pkg"
        apt-get "${APT[@]}" -qq -t bookworm-backports download "$pkg"
        dpkg-deb -x "$pkg"_*.deb "$DEST/root"
    done
done
cat > "$DEST/icd.json" <<JSON
{"file_format_version": "1.0.0",
 "ICD": {"library_path": "root/usr/lib/x86_64-linux-gnu/libvulkan_lvp.so", "api_version": "1.3.0"}}
JSON
echo "$LIB" > "$DEST/libdir"
touch "$DEST/.complete"
echo "vulkan: lavapipe $(ls "$WORK"/debs/mesa-vulkan-drivers_*.deb | sed -E 's/.*_([^_]+)_[^_]+\.deb/\1/') in $DEST"
