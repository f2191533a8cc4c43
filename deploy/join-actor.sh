#!/usr/bin/env bash
# Start one more actor on this machine and join a running run.
#   deploy/join-actor.sh [--credentials DIR] RUN ROUTER_ENDPOINT [INDEX]
#   e.g. deploy/join-actor.sh button-press-s0-20261213-120000 tcp/10.0.0.5:7447 2
# The actor fetches the run's resolved config from the launcher through the router, so image
# size, task and network shapes always match. INDEX seeds its environment (use one not taken).
# --credentials DIR: the run's router checks credentials (zenoh.credentials, deploy/security.md):
# DIR is this machine's folder holding actor-INDEX.json from the run's `make credentials` (each actor logs
# in as its own id, actor-INDEX, and may speak only as itself; INDEX is then required: one the run's
# own actors (0 … actors.count − 1) and the other joiners do not use).
set -euo pipefail
cd "$(dirname "$0")/.."
USAGE="usage: deploy/join-actor.sh [--credentials DIR] RUN ROUTER_ENDPOINT [INDEX]"
CREDENTIALS=""
if [ "${1:-}" = "--credentials" ]; then
  CREDENTIALS=${2:?$USAGE}
  shift 2
fi
RUN=${1:?$USAGE}
ROUTER=${2:?$USAGE}
if [ -n "$CREDENTIALS" ]; then
  INDEX=${3:?"$USAGE (with --credentials: the INDEX of an actor-INDEX.json in $CREDENTIALS)"}
  ID="actor-$INDEX"
  [ -f "$CREDENTIALS/$ID.json" ] || { echo "error: $CREDENTIALS has no $ID.json (copy it from the machine that ran \`make credentials\`; ACTORS=N there makes actor-0 … actor-<N-1>)" >&2; exit 2; }
else
  INDEX=${3:-$(( 100 + RANDOM % 900 ))}
  ID="actor-$(hostname -s)-$INDEX"
fi
make install >/dev/null
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/python -m services.actor --join "$RUN" --router "$ROUTER" --index "$INDEX" --id "$ID" \
  ${CREDENTIALS:+"zenoh.credentials=$CREDENTIALS"}
