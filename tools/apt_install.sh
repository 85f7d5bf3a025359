#!/usr/bin/env bash
# apt_install WHY PACKAGE...: install Debian packages with apt-get (sudo where needed and present), progress to
# stderr; returns non-zero when there is no apt-get or the install failed. Sourced by system_deps.sh and
# photo_packages.sh, the one home of this block.
apt_install() {
  local why="$1"; shift
  command -v apt-get >/dev/null 2>&1 || return 2
  local sudo=""
  [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1 && sudo="sudo"
  echo "installing $* ($why)" >&2
  $sudo apt-get update -qq >&2 && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq \
    --no-install-recommends "$@" >&2
}
