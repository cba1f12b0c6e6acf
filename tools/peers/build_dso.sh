#!/usr/bin/env bash
# build_dso.sh [--dso-src DIR] [--pangolin-src DIR] [--prefix DIR] [--jobs N]
#
# Builds DSO (JakobEngel/dso at 7b0c99f) and Pangolin v0.6 (its viewer library, which dso_dataset
# links) into ~/.cache/mgslam/peers (or --prefix), for mgslam.bench.dso. Two patches from this
# folder: dso-build-fixes.patch (Boost 1.74 placeholders, OpenCV 4 imread flags, an empty-vector
# guard in a debug plot) and dso-log-all-frames.patch (option logallposes=1: result.txt holds
# every tracked frame, not only the marginalized keyframes; the default is unchanged). The Debian
# packages it needs are installed where missing (apt-get, as root). A source DIR may be a source
# tree or a git repository (a bare mirror too); without one the public repository is cloned.
# Ends with one line: "build_dso: OK <binary>" or "build_dso: FAILED <step>: <why> (log: FILE)".
set -uo pipefail

DSO_COMMIT=7b0c99f
PANGOLIN_TAG=v0.6
DSO_URL=https://github.com/JakobEngel/dso.git
PANGOLIN_URL=https://github.com/stevenlovegrove/Pangolin.git
PACKAGES=(build-essential cmake git libeigen3-dev libopencv-dev libboost-system-dev
  libboost-thread-dev libboost-filesystem-dev libsuitesparse-dev libglew-dev libepoxy-dev
  libwayland-dev libxkbcommon-dev wayland-protocols libegl1-mesa-dev libzip-dev)

here=$(cd "$(dirname "$0")" && pwd)
patches=("$here/dso-build-fixes.patch" "$here/dso-log-all-frames.patch")
prefix="${HOME}/.cache/mgslam/peers"
dso_src="" pangolin_src="" jobs=2
while [ $# -gt 0 ]; do
  case "$1" in
    --dso-src) dso_src=$2; shift 2 ;;
    --pangolin-src) pangolin_src=$2; shift 2 ;;
    --prefix) prefix=$2; shift 2 ;;
    --jobs) jobs=$2; shift 2 ;;
    -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
    *) echo "build_dso: FAILED arguments: unknown option $1"; exit 2 ;;
  esac
done
mkdir -p "$prefix/logs"
log="$prefix/logs/build_dso.log"
: > "$log"
fail() { echo "build_dso: FAILED $1: $2 (log: $log)"; exit 1; }
run() { echo "+ $*" >> "$log"; nice -n 19 "$@" >> "$log" 2>&1; }

# Debian packages, only those missing
missing=()
for p in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  [ "$(id -u)" = 0 ] || fail packages "missing ${missing[*]} and not root to apt-get them"
  run apt-get update -q || fail packages "apt-get update failed"
  DEBIAN_FRONTEND=noninteractive run apt-get install -y -q --no-install-recommends "${missing[@]}" \
    || fail packages "apt-get install ${missing[*]} failed"
fi

# checkout SRC REV URL DEST: DEST holds SRC (a tree, or a git repository at REV) or a clone of URL
checkout() {
  local src=$1 rev=$2 url=$3 dest=$4
  rm -rf "$dest"; mkdir -p "$dest"
  if [ -z "$src" ]; then
    run git clone -q "$url" "$dest" && run git -C "$dest" checkout -q "$rev"
  elif git -C "$src" rev-parse --git-dir >/dev/null 2>&1; then
    git -C "$src" archive "$rev" 2>>"$log" | tar -x -C "$dest"
  elif [ -d "$src" ]; then
    cp -a "$src/." "$dest/"
  else
    return 1
  fi
}

src="$prefix/src"
checkout "$pangolin_src" "$PANGOLIN_TAG" "$PANGOLIN_URL" "$src/pangolin" \
  || fail pangolin-source "cannot get Pangolin $PANGOLIN_TAG from ${pangolin_src:-$PANGOLIN_URL}"
checkout "$dso_src" "$DSO_COMMIT" "$DSO_URL" "$src/dso" \
  || fail dso-source "cannot get DSO $DSO_COMMIT from ${dso_src:-$DSO_URL}"

started=$(date +%s)
pb="$prefix/build/pangolin"
run cmake -S "$src/pangolin" -B "$pb" -DCMAKE_BUILD_TYPE=Release \
  -DCMAKE_INSTALL_PREFIX="$prefix/pangolin" -DBUILD_EXAMPLES=OFF -DBUILD_TESTS=OFF \
  -DBUILD_TOOLS=OFF -DBUILD_PANGOLIN_PYTHON=OFF -DBUILD_PYPANGOLIN_MODULE=OFF \
  -DBUILD_PANGOLIN_FFMPEG=OFF \
  || fail pangolin-configure "cmake failed"
run cmake --build "$pb" -- -j"$jobs" || fail pangolin-build "make failed"
run cmake --install "$pb" || fail pangolin-install "install failed"

for p in "${patches[@]}"; do
  run patch -d "$src/dso" -p1 -i "$p" || fail dso-patch "$p does not apply"
done
db="$prefix/build/dso"
run cmake -S "$src/dso" -B "$db" -DCMAKE_BUILD_TYPE=Release \
  -DCMAKE_PREFIX_PATH="$prefix/pangolin" -DPangolin_DIR="$prefix/pangolin/lib/cmake/Pangolin" \
  || fail dso-configure "cmake failed"
grep -q "compiling dso_dataset" "$log" \
  || fail dso-configure "OpenCV or Pangolin not found: dso_dataset is not built without both"
run cmake --build "$db" -- -j"$jobs" || fail dso-build "make failed"
binary="$db/bin/dso_dataset"
[ -x "$binary" ] || fail dso-build "no $binary after the build"
mkdir -p "$prefix/bin"
ln -sfn "$binary" "$prefix/bin/dso_dataset"
echo "DSO $DSO_COMMIT, Pangolin $PANGOLIN_TAG, built in $(( $(date +%s) - started )) s" > "$prefix/dso.version"
echo "build_dso: OK $prefix/bin/dso_dataset (built in $(( $(date +%s) - started )) s)"
