#!/usr/bin/env bash
# Start the player process. Usage: run_player.sh DATASET [extra dvi-player options, e.g. --realtime 1]
# Connects to the backend and frontend; waits for their subscriptions before streaming.
set -euo pipefail
dataset="$1"; shift
exec dvi-player "$dataset" --namespace "${DVI_NAMESPACE:-default}" \
  --listen "tcp/127.0.0.1:${PLAYER_PORT:-7450}" --connect "tcp/127.0.0.1:${BACKEND_PORT:-7451}" \
  --connect "tcp/127.0.0.1:${FRONTEND_PORT:-7452}" "$@"
