#!/usr/bin/env bash
# Regenerate proto/dvi_pb2.py and proto/dvi_pb2.pyi from proto/dvi.proto (commit the result).
#
# Needs the dev extra: pip install -e '.[proto]'  (grpcio-tools bundles protoc; no system protoc).
# The protoc version is pinned so the output is byte-identical on every machine, and the gencode
# version it stamps (7.35.1) is the floor of the `protobuf` runtime in pyproject.toml.
# Usage: bash proto/generate.sh [PYTHON]   (default: .venv/bin/python if present, else python3)
set -euo pipefail

EXPECTED_PROTOC="libprotoc 35.1"   # bundled by grpcio-tools 1.85.x

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
py="${1:-}"
if [[ -z "$py" ]]; then
  if [[ -x .venv/bin/python ]]; then py=.venv/bin/python; else py=python3; fi
fi

have="$("$py" -m grpc_tools.protoc --version 2>/dev/null || true)"
if [[ "$have" != "$EXPECTED_PROTOC" ]]; then
  echo "generate.sh: need '$EXPECTED_PROTOC' from grpcio-tools (got '${have:-none}');" \
       "install with: $py -m pip install -e '.[proto]'" >&2
  exit 1
fi

# -I . with the file named proto/dvi.proto: any import between our .proto files becomes
# `from proto import x_pb2`, which works for the installed top-level `proto` package.
"$py" -m grpc_tools.protoc -I . --python_out=. --pyi_out=. proto/dvi.proto
# The schema's hash next to the gencode lets CI (without protoc) notice a .proto edited but not regenerated.
"$py" -c 'import hashlib, sys; print(hashlib.sha256(open(sys.argv[1], "rb").read()).hexdigest())' \
  proto/dvi.proto > proto/dvi.proto.sha256
echo "generated proto/dvi_pb2.py proto/dvi_pb2.pyi proto/dvi.proto.sha256 with $have"
