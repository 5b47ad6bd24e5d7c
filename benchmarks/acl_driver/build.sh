#!/bin/sh
# Build acl_driver against ACL's and RTM's headers (found through ACL_ROOT and RTM_ROOT, never copied here).
# Usage: ACL_ROOT=/path/to/acl RTM_ROOT=/path/to/rtm sh build.sh [OUTPUT]
# (OUTPUT defaults to $TMPDIR/acl_driver, outside the repository; CXX and CXXFLAGS override the compiler.)
set -eu
: "${ACL_ROOT:?set ACL_ROOT to an ACL source tree (its includes/ folder holds acl/)}"
: "${RTM_ROOT:?set RTM_ROOT to an RTM source tree (its includes/ folder holds rtm/)}"
here=$(cd "$(dirname "$0")" && pwd)
out=${1:-"${TMPDIR:-/tmp}/acl_driver"}
${CXX:-g++} -std=c++17 ${CXXFLAGS:--O2 -DNDEBUG} -I"$ACL_ROOT/includes" -I"$RTM_ROOT/includes" \
    "$here/acl_driver.cpp" -o "$out"
echo "$out"
