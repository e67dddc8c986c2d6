#!/usr/bin/env bash
# For later device calls: add one carried part of build_site.sh's archive on the warm machine.
#   bash experiments/results/stopmodel/mjx_gpu/session17/site_part.sh .whl_min/site.part.aa
# appends the part to /tmp/site.tar.xz (a part already added is skipped) and, once the archive's
# SHA-256 is .whl_min/site.sha256's, unpacks it into /tmp/site and prints "site ready"; until
# then it prints how many bytes are there. Exit 0 either way; 3 if the part is missing.
# Carry .whl_min/site.sha256 with the last part (or with every one).
set -u
part=${1:?usage: site_part.sh PART}
[ -f "$part" ] || { echo "no part $part here: name it in carry"; exit 3; }
name=$(basename "$part")
grep -qx "$name" /tmp/site.parts 2>/dev/null || { cat "$part" >> /tmp/site.tar.xz && echo "$name" >> /tmp/site.parts; }
if [ -f .whl_min/site.sha256 ] && [ "$(sha256sum /tmp/site.tar.xz | cut -d' ' -f1)" = "$(cat .whl_min/site.sha256)" ]; then
  mkdir -p /tmp/site && tar xJf /tmp/site.tar.xz -C /tmp/site && echo "site ready"
else
  echo "site: $(stat -c %s /tmp/site.tar.xz) bytes from $(wc -l < /tmp/site.parts) part(s)"
fi
