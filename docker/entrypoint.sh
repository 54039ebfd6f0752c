#!/usr/bin/env bash
# Container entrypoint: `serve` (the CDS service) or `sim` (the PyBullet client); anything
# else is run as a `cds` sub-command (`ray ...`: Ray's own command, in the sweep image; `sweep`
# joins RAY_ADDRESS's cluster first). The configuration is a mounted TOML file.
set -euo pipefail
config="${CDS_CONFIG:-/etc/cds/cds.toml}"
cmd="${1:-serve}"
shift || true
case "$cmd" in
  serve)  exec cds serve --config "$config" "$@" ;;
  sim)    exec cds sim --config "$config" "$@" ;;
  health) exec cds health --config "$config" "$@" ;;
  ray)    exec ray "$@" ;;
  sweep)
    # A Ray driver runs on a node of its cluster: with RAY_ADDRESS, this container joins
    # it first as a node with no CPUs (it runs no trials, only the sweep's driver).
    if [ -n "${RAY_ADDRESS:-}" ]; then
      ray start --address "$RAY_ADDRESS" --num-cpus 0 --disable-usage-stats >/dev/null
    fi
    exec cds sweep "$@" ;;
  *)      exec cds "$cmd" "$@" ;;
esac
