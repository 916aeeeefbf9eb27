#!/usr/bin/env bash
# Start the frontend process. Usage: run_frontend.sh DATASET [extra dvi-frontend options]
# Listens on tcp/127.0.0.1:${FRONTEND_PORT:-7452} and connects to the backend on ${BACKEND_PORT:-7451}.
set -euo pipefail
dataset="$1"; shift
exec dvi-frontend "$dataset" --namespace "${DVI_NAMESPACE:-default}" \
  --listen "tcp/127.0.0.1:${FRONTEND_PORT:-7452}" --connect "tcp/127.0.0.1:${BACKEND_PORT:-7451}" "$@"
