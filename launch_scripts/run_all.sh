#!/usr/bin/env bash
# Start backend, frontend and player by hand (what `dvi-slam run` does for you), then wait.
# Usage: run_all.sh DATASET OUT [--sensors mono-imu] [--solver lm]   (solver is passed to the backend only)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
dataset="$1"; out="$2"; shift 2
sensors=(); solver=()
while [ $# -gt 0 ]; do
  case "$1" in
    --sensors) sensors=(--sensors "$2"); shift 2 ;;
    --solver) solver=(--solver "$2"); shift 2 ;;
    *) echo "unknown option $1" >&2; exit 2 ;;
  esac
done
export DVI_NAMESPACE="${DVI_NAMESPACE:-run-$$}"
bash "$here/run_backend.sh" "$dataset" "$out" "${sensors[@]}" "${solver[@]}" & be=$!
bash "$here/run_frontend.sh" "$dataset" "${sensors[@]}" & fe=$!
bash "$here/run_player.sh" "$dataset" "${sensors[@]}" & pl=$!
trap 'kill $be $fe $pl 2>/dev/null || true' EXIT
wait $be
echo "trajectory: $out/trajectory.tum"
