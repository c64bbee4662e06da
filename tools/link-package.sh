#!/bin/sh
# Presents the repository to the catkin workspace as src/softtrack: a folder of links to the
# repository's top-level entries, except the build output (.venv, build/, demo/ ...).
# Why not one link to the whole repository: the workspace lives inside the repository, so such a
# link is a loop (src/softtrack/build/catkin_ws/src/softtrack/...) that roslaunch, rostest and
# rosrun follow while they search the package for a file, finding every file many times.
set -eu
repo=$1
pkg=$2
[ -L "$pkg" ] && rm "$pkg"  # an older layout: one link to the whole repository
mkdir -p "$pkg"
for entry in "$repo"/* "$repo"/.ci; do
  name=$(basename "$entry")
  case "$name" in build|demo|bench-out|suite-out|'*') continue ;; esac
  [ -e "$entry" ] || continue
  ln -sfn "$entry" "$pkg/$name"
done
# links to entries that no longer exist
for link in "$pkg"/* "$pkg"/.ci; do
  [ -L "$link" ] && [ ! -e "$link" ] && rm "$link"
done
exit 0
