#!/usr/bin/env bash
# Start the backend process. Usage: run_backend.sh DATASET OUT [extra dvi-backend options]
# Listens on tcp/127.0.0.1:${BACKEND_PORT:-7451}; set DVI_NAMESPACE to share a run with the other two.
set -euo pipefail
dataset="$1"; out="$2"; shift 2
exec dvi-backend "$dataset" --out "$out" --namespace "${DVI_NAMESPACE:-default}" \
  --listen "tcp/127.0.0.1:${BACKEND_PORT:-7451}" "$@"
