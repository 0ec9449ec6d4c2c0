#!/usr/bin/env bash
# MuJoCo Warp for the leased GPU machine, whose calls carry 64 MiB: warp-lang's wheel is 149 MB (warp.so 298 MB,
# 78 MB with xz), so it travels in two parts over two calls on one warm machine.
#   bash scripts/warp_parts.sh        # here: .wpa/ (the package without its libraries + warp.so.xz's first
#                                     # part, sized to travel beside .whl/) and .wpb/ (the rest + its sha256)
# Call 1 (carry [".whl", ".wpa"]), after the usual .whl install into /tmp/site:
#   mkdir -p /tmp/wp && cp .wpa/* /tmp/wp/
# Call 2 on the same warm machine (carry [".wpb"]):
#   cat /tmp/wp/so.xz.00 .wpb/so.xz.01 > /tmp/wp/so.xz && echo "$(cut -d' ' -f1 .wpb/sha256)  /tmp/wp/so.xz" |
#   sha256sum -c && tar -xJf /tmp/wp/warp_py.tar.xz -C /tmp/site && xz -d -c /tmp/wp/so.xz > /tmp/site/warp/bin/warp.so
# warp-clang.so (Warp's CPU compiler) stays behind: on the GPU machine Warp runs on the GPU only.
set -euo pipefail
root=$(git rev-parse --show-toplevel); cd "$root"
for d in /.wpa/ /.wpb/; do grep -qxF "$d" .git/info/exclude 2>/dev/null || echo "$d" >> .git/info/exclude; done
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 -d "$tmp" warp-lang==1.18.0
(cd "$tmp" && unzip -q warp_lang-*.whl && xz -T0 -9 -c warp/bin/warp.so > so.xz && \
  tar --exclude='warp/bin/*.so' --exclude=warp/examples --exclude=warp/tests -cJf warp_py.tar.xz warp warp_lang-*.dist-info)
rm -rf .wpa .wpb; mkdir -p .wpa .wpb
tree=$(git ls-files -z | xargs -0 du -cb | tail -1 | cut -f1)
whl=$(du -sb .whl 2>/dev/null | cut -f1 || echo 0)
first=$((67108864 - tree - whl - $(stat -c %s "$tmp/warp_py.tar.xz") - 600000))
head -c "$first" "$tmp/so.xz" > .wpa/so.xz.00
tail -c +$((first + 1)) "$tmp/so.xz" > .wpb/so.xz.01
cp "$tmp/warp_py.tar.xz" .wpa/
(cd "$tmp" && sha256sum so.xz) > .wpb/sha256
du -sb .wpa .wpb
