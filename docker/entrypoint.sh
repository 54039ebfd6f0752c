#!/usr/bin/env bash
# Container entrypoint: `serve` (the CDS service) or `sim` (the PyBullet client); anything
# else is run as a `cds` sub-command (`ray ...`: Ray's own command, in the sweep image). The configuration is a mounted TOML file.
set -euo pipefail
config="${CDS_CONFIG:-/etc/cds/cds.toml}"
cmd="${1:-serve}"
shift || true
case "$cmd" in
  serve)  exec cds serve --config "$config" "$@" ;;
  sim)    exec cds sim --config "$config" "$@" ;;
  health) exec cds health --config "$config" "$@" ;;
  ray)    exec ray "$@" ;;
  *)      exec cds "$cmd" "$@" ;;
esac
