#!/bin/sh
# Installs libftact into PREFIX: lib/libftact.so.1.0 (SONAME libftact.so.1) with the links
# libftact.so.1 and libftact.so, lib/libftact.a, include/ftact.h and lib/pkgconfig/ftact.pc
# (generated here from ftact.pc.in for PREFIX).
#
#   cargo build --release -p firmware_api
#   sh firmware_api/install.sh /usr/local [target/release]
set -eu
here=$(cd "$(dirname "$0")" && pwd)
prefix=${1:?usage: install.sh PREFIX [BUILD_DIR]}
build=${2:-${CARGO_TARGET_DIR:-$here/../target}/release}
version=$(sed -n 's/^version = "\(.*\)"$/\1/p' "$here/../Cargo.toml" | head -n 1)
for f in libftact.so libftact.a; do
    [ -f "$build/$f" ] || { echo "install.sh: $build/$f not found (cargo build --release -p firmware_api)" >&2; exit 1; }
done
mkdir -p "$prefix/lib/pkgconfig" "$prefix/include"
cp "$here/include/ftact.h" "$prefix/include/ftact.h"
rm -f "$prefix/lib/libftact.so.1.0" "$prefix/lib/libftact.so.1" "$prefix/lib/libftact.so"
cp "$build/libftact.so" "$prefix/lib/libftact.so.1.0"
ln -s libftact.so.1.0 "$prefix/lib/libftact.so.1"
ln -s libftact.so.1 "$prefix/lib/libftact.so"
cp "$build/libftact.a" "$prefix/lib/libftact.a"
sed -e "s|@PREFIX@|$prefix|g" -e "s|@VERSION@|$version|g" "$here/ftact.pc.in" > "$prefix/lib/pkgconfig/ftact.pc"
