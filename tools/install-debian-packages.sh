#!/bin/sh
# Installs the Debian packages listed in tools/debian-packages.txt, only when some are missing,
# so that a second `make setup` costs a dpkg query and nothing more.
set -eu
list="$(dirname "$0")/debian-packages.txt"
pkgs=$(grep -v '^#' "$list" | grep -v '^$')
missing=""
for p in $pkgs; do
  status=$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null || true)
  case "$status" in *" installed") ;; *) missing="$missing $p" ;; esac
done
if [ -z "$missing" ]; then
  echo "Debian packages: all $(echo $pkgs | wc -w) present"
  exit 0
fi
echo "Debian packages: installing$missing"
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO=sudo
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $missing
