#!/usr/bin/env bash
# `make deploy-check`: build the image and run the compose stack for real, as a new user would.
#
#   1. a local base image (docker/check/base-image.sh) where no registry can be reached;
#   2. the service image (docker/Dockerfile) and the router stand-in (docker/check/router);
#   3. a missing model refused before anything starts;
#   4. the stack up (router, service, sim): the service healthy, then an operator on the
#      host sends a grasp and a target through the router and the robot moves
#      (docker/check/drive.py), and `cds health` answers;
#   5. the stack down, whatever happened.
# Needs a running Docker engine and docker-compose; run from the repository (make sets .venv).
set -euo pipefail
cd "$(dirname "$0")/../.."
base="${CDS_BASE_IMAGE:-cds-base:bookworm}"
project=cdscheck
compose=(docker-compose -p "$project" -f docker/compose.yaml -f docker/check/compose.check.yaml)
step() { printf '\n== %s\n' "$*"; }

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

cleanup() { "${compose[@]}" down -v --remove-orphans >/dev/null 2>&1 || true; }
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

step "the stack up"
"${compose[@]}" up --no-build -d
service="$("${compose[@]}" ps -q service)"
for _ in $(seq 90); do
  health="$(docker inspect --format '{{.State.Health.Status}}' "$service")"
  [ "$health" = healthy ] && break
  sleep 1
done
"${compose[@]}" ps
[ "$health" = healthy ] || { "${compose[@]}" logs --tail 30; echo "deploy-check: the service is $health" >&2; exit 1; }
echo "service user: $(docker exec "$service" id -u)"

step "an operator drives the robot through the router"
python docker/check/drive.py || { "${compose[@]}" logs --tail 30; exit 1; }

step "deploy-check passed"
