#!/usr/bin/env bash
# Start one more actor on this machine and join a running run.
#   deploy/join-actor.sh RUN ROUTER_ENDPOINT [INDEX]
#   e.g. deploy/join-actor.sh button-press-s0-20261213-120000 tcp/10.0.0.5:7447 2
# The actor fetches the run's resolved config from the launcher through the router, so image
# size, task and network shapes always match. INDEX seeds its environment (use one not taken).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:?usage: deploy/join-actor.sh RUN ROUTER_ENDPOINT [INDEX]}
ROUTER=${2:?usage: deploy/join-actor.sh RUN ROUTER_ENDPOINT [INDEX]}
INDEX=${3:-$(( 100 + RANDOM % 900 ))}
make install >/dev/null
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/python -m services.actor --join "$RUN" --router "$ROUTER" --index "$INDEX" --id "actor-$(hostname -s)-$INDEX"
