#!/usr/bin/env bash
# `make deploy-check`: build the image and run the compose stack for real, as a new user would.
#
#   1. a local base image (docker/check/base-image.sh) where no registry can be reached;
#   2. the service image (docker/Dockerfile) and the router stand-in (docker/check/router);
#   3. a missing model refused before anything starts;
#   4. the stack up (router, service, sim): the service healthy, then an operator on the
#      host sends a grasp and a target through the router and the robot moves
#      (docker/check/drive.py), and `cds health` answers;
#   5. the same stack over TLS (docker/compose.tls.yaml, certificates from
#      docker/tls/make-certs.sh): the operator drives it on tls/localhost:7447 with the CA,
#      and plain tcp on that port opens no session;
#   6. the stack down, whatever happened.
# A run that passes writes its transcript (the steps and what the operator saw) to
# docs/deploy-check.md (DEPLOY_CHECK_REPORT names another file, or "" for none).
# Needs a running Docker engine and docker-compose; run from the repository (make sets .venv).
set -euo pipefail
cd "$(dirname "$0")/../.."
base="${CDS_BASE_IMAGE:-cds-base:bookworm}"
project=cdscheck
compose=(docker-compose -p "$project" -f docker/compose.yaml -f docker/check/compose.check.yaml)
step() { printf '\n== %s\n' "$*"; }
report="${DEPLOY_CHECK_REPORT-docs/deploy-check.md}"
transcript="$(mktemp)"
exec > >(tee "$transcript") 2>&1

docker info >/dev/null 2>&1 || { echo "deploy-check: no Docker engine answers (start dockerd)" >&2; exit 1; }
command -v docker-compose >/dev/null || { echo "deploy-check: docker-compose is missing" >&2; exit 1; }

if [ ! -f out/demo/grasp_set.json ]; then
  step "no out/demo/grasp_set.json: learning one (cds generate-demos + cds learn)"
  cds generate-demos -o out/demo/demos >/dev/null
  cds learn out/demo/demos -o out/demo/grasp_set.json
fi

step "base image $base"
docker/check/base-image.sh "$base"

step "build the images"
t0=$SECONDS
DOCKER_BUILDKIT=0 docker build -q --network host --build-arg BASE="$base" -f docker/Dockerfile -t cds_service:check . >/dev/null
echo "cds_service:check built in $((SECONDS - t0)) s, $(docker image inspect --format '{{.Size}}' cds_service:check | awk '{printf "%.0f MB", $1/1e6}')"
DOCKER_BUILDKIT=0 docker build -q --network host --build-arg BASE="$base" -f docker/check/router/Dockerfile \
  -t cds-zenoh-standin:check . >/dev/null
echo "cds-zenoh-standin:check built"

tls=(-f docker/compose.tls.yaml)
cleanup() { "${compose[@]}" "${tls[@]}" down -v --remove-orphans >/dev/null 2>&1 || true; }
trap cleanup EXIT

step "a missing model is refused before anything starts"
missing="$(mktemp -d)/grasp_set.json"
if CDS_MODEL="$missing" "${compose[@]}" up --no-build -d service >/tmp/cds-deploy-missing.log 2>&1; then
  echo "deploy-check: the stack started without its model" >&2; exit 1
fi
[ ! -e "$missing" ] || { echo "deploy-check: compose created $missing" >&2; exit 1; }
grep -q "bind source path does not exist: $missing" /tmp/cds-deploy-missing.log \
  || { cat /tmp/cds-deploy-missing.log; echo "deploy-check: refused, but not for the missing model" >&2; exit 1; }
echo "refused: $(grep -m1 "bind source path" /tmp/cds-deploy-missing.log)"
cleanup

# The stack up (compose files: "$@"), the service healthy.
up_until_healthy() {
  "${compose[@]}" "$@" up --no-build -d
  service="$("${compose[@]}" "$@" ps -q service)"
  for _ in $(seq 90); do
    health="$(docker inspect --format '{{.State.Health.Status}}' "$service")"
    [ "$health" = healthy ] && break
    sleep 1
  done
  "${compose[@]}" "$@" ps
  [ "$health" = healthy ] || { "${compose[@]}" "$@" logs --tail 30; echo "deploy-check: the service is $health" >&2; exit 1; }
}

step "the stack up"
up_until_healthy
echo "service user: $(docker exec "$service" id -u)"

step "an operator drives the robot through the router"
python docker/check/drive.py || { "${compose[@]}" logs --tail 30; exit 1; }
cleanup

step "the stack over TLS (docker/compose.tls.yaml)"
CDS_TLS_DIR="$(mktemp -d)"
export CDS_TLS_DIR
docker/tls/make-certs.sh "$CDS_TLS_DIR" zenoh localhost 127.0.0.1
up_until_healthy "${tls[@]}"
"${compose[@]}" "${tls[@]}" logs zenoh | grep -m1 "router" || true
step "an operator drives the robot over TLS; plain tcp opens no session"
CDS_ZENOH_CONNECT=tls/localhost:7447 CDS_ZENOH_TLS_ROOT_CA="$CDS_TLS_DIR/ca.pem" \
  python docker/check/drive.py --refused tcp/localhost:7447 || { "${compose[@]}" "${tls[@]}" logs --tail 30; exit 1; }

step "deploy-check passed"
if [ -n "$report" ]; then
  commit="$(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
  git diff --quiet HEAD -- . ":(exclude)$report" 2>/dev/null || commit+=" with local changes"
  {
    echo "# \`make deploy-check\`: the last run that passed"
    echo
    echo "Written by \`docker/check/deploy-check.sh\` (docs/deployment.md); $(date -u +%Y-%m-%d), commit"
    echo "$commit, $(nproc) cores."
    echo "Build times and sizes depend on the machine and its build cache."
    echo
    echo '```'
    grep -E '^== |built|^refused: |Up \(healthy\)|^service user|^wrote |router stand-in|^  [^ ]' "$transcript" | sed -E 's/\x1b\[[0-9;]*m//g'
    echo '```'
  } > "$report"
  echo "wrote $report"
fi
