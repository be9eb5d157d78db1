#!/bin/sh
# Installs libftact into PREFIX: lib/libftact.so.1.0 (SONAME libftact.so.1) with the links
# libftact.so.1 and libftact.so, lib/libftact.a, include/ftact.h, lib/pkgconfig/ftact.pc
# (generated here from ftact.pc.in for PREFIX) and the CMake package lib/cmake/ftact/
# (ftactConfig.cmake, relocatable, and ftactConfigVersion.cmake, from cmake/*.in; no CMake needed).
#
#   cargo build --release -p firmware_api
#   sh firmware_api/install.sh /usr/local [target/release]
set -eu
here=$(cd "$(dirname "$0")" && pwd)
prefix=${1:?usage: install.sh PREFIX [BUILD_DIR]}
build=${2:-${CARGO_TARGET_DIR:-$here/../target}/release}
version=$(sed -n 's/^version = "\(.*\)"$/\1/p' "$here/../Cargo.toml" | head -n 1)
soname=libftact.so.1
realname=libftact.so.1.0
for f in libftact.so libftact.a; do
    [ -f "$build/$f" ] || { echo "install.sh: $build/$f not found (cargo build --release -p firmware_api)" >&2; exit 1; }
done
mkdir -p "$prefix/lib/pkgconfig" "$prefix/lib/cmake/ftact" "$prefix/include"
cp "$here/include/ftact.h" "$prefix/include/ftact.h"
rm -f "$prefix/lib/$realname" "$prefix/lib/$soname" "$prefix/lib/libftact.so"
cp "$build/libftact.so" "$prefix/lib/$realname"
ln -s "$realname" "$prefix/lib/$soname"
ln -s "$soname" "$prefix/lib/libftact.so"
cp "$build/libftact.a" "$prefix/lib/libftact.a"
sed -e "s|@PREFIX@|$prefix|g" -e "s|@VERSION@|$version|g" "$here/ftact.pc.in" > "$prefix/lib/pkgconfig/ftact.pc"
sed -e "s|@REALNAME@|$realname|g" -e "s|@SONAME@|$soname|g" "$here/cmake/ftactConfig.cmake.in" \
    > "$prefix/lib/cmake/ftact/ftactConfig.cmake"
sed -e "s|@VERSION@|$version|g" -e "s|@VERSION_MAJOR@|${version%%.*}|g" "$here/cmake/ftactConfigVersion.cmake.in" \
    > "$prefix/lib/cmake/ftact/ftactConfigVersion.cmake"
