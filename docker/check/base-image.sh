#!/usr/bin/env bash
# A local stand-in for the Dockerfile's base (python:3.11-slim) where no image registry
# can be reached: Debian bookworm (Python 3.11) from debootstrap, imported as an image.
# The host's CA bundle goes in, and pip is told to use it (PIP_CERT), so that pip inside
# the build trusts what the host trusts.
#
#   docker/check/base-image.sh NAME      (root; debootstrap and a running dockerd)
set -euo pipefail
name="${1:?usage: base-image.sh NAME}"
if docker image inspect "$name" >/dev/null 2>&1; then
  echo "base image $name: already there"
  exit 0
fi
command -v debootstrap >/dev/null || { echo "base-image.sh: debootstrap is missing (apt-get install debootstrap)" >&2; exit 1; }
root="$(mktemp -d /var/tmp/cds-base.XXXXXX)"
trap 'rm -rf "$root"' EXIT
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
  bookworm "$root" "${DEBIAN_MIRROR:-http://deb.debian.org/debian}" >/dev/null
if [ -f /etc/ssl/certs/ca-certificates.crt ]; then
  cp /etc/ssl/certs/ca-certificates.crt "$root/etc/ssl/certs/ca-certificates.crt"
fi
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
tar -C "$root" -c . | docker import -c 'ENV LANG=C.UTF-8' -c 'ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt' - "$name" >/dev/null
echo "base image $name: $(docker image inspect --format '{{.Size}}' "$name" | awk '{printf "%.0f MB", $1/1e6}')"
