#!/usr/bin/env bash
# The emulated headset of the VR browser tests: iwer 2.5.0 (Meta's WebXR emulation runtime, MIT),
# its UMD bundle (global `IWER`) fetched from the npm registry into a cache outside the clone,
#   ${EXBODY_CACHE_DIR:-~/.cache/exbody}/iwer-2.5.0/iwer.min.js
# after checking the tarball against the registry's pinned sha512. Prints the bundle's path.
# Never committed; only tests/test_e2e_vr.py injects it (the product page knows nothing of it).
# Exit 1 (with the reason on stderr) when it cannot be had: offline, no npm, a bad checksum.
set -euo pipefail

VERSION=2.5.0
# npm view iwer@2.5.0 dist.integrity
INTEGRITY="sha512-grq7iMyWo4s2DYnATKLPPoAByhcNuwLjMHHOILrFU9q8EGHIEzHyUuq1mz+9Xqy6+xrYPn3Ho8Z9eymZCE+D6w=="
# sha256 of package/build/iwer.min.js in that tarball: the cached copy is checked against it on every use.
BUNDLE_SHA256=23d8640949f19db4b1e70398b30e084e4aa555f3a81e4329da3fac1a70b39542

dir="${EXBODY_CACHE_DIR:-$HOME/.cache/exbody}/iwer-$VERSION"
bundle="$dir/iwer.min.js"

if [ -f "$bundle" ] && echo "$BUNDLE_SHA256  $bundle" | sha256sum -c --status; then
  echo "$bundle"
  exit 0
fi

command -v npm > /dev/null || { echo "setup_iwer.sh: npm is needed to fetch iwer@$VERSION (apt-get install npm)" >&2; exit 1; }
tmp=$(mktemp -d /tmp/exbody-iwer-XXXXXX)
trap 'rm -rf "$tmp"' EXIT
if ! (cd "$tmp" && npm pack --loglevel=error "iwer@$VERSION" > pack.log 2>&1); then
  echo "setup_iwer.sh: npm pack iwer@$VERSION failed (offline?): $(head -n 2 "$tmp/pack.log" | tr "\n" " ")" >&2
  exit 1
fi
tarball="$tmp/iwer-$VERSION.tgz"
got="sha512-$(openssl dgst -sha512 -binary "$tarball" | base64 -w0)"
if [ "$got" != "$INTEGRITY" ]; then
  echo "setup_iwer.sh: iwer-$VERSION.tgz has integrity $got, expected $INTEGRITY: not used" >&2
  exit 1
fi
tar -xzf "$tarball" -C "$tmp" package/build/iwer.min.js package/LICENSE
if ! echo "$BUNDLE_SHA256  $tmp/package/build/iwer.min.js" | sha256sum -c --status; then
  echo "setup_iwer.sh: package/build/iwer.min.js of iwer-$VERSION differs from the pinned sha256: not used" >&2
  exit 1
fi
mkdir -p "$dir"
cp "$tmp/package/LICENSE" "$dir/LICENSE"
cp "$tmp/package/build/iwer.min.js" "$bundle.part"
mv "$bundle.part" "$bundle"
echo "$bundle"
