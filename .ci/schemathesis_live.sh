#!/usr/bin/env bash
# The OpenAPI document against a live server: schemathesis's CLI, every phase (examples, coverage,
# fuzzing, stateful through the document's links) and its default checks, with three fixed seeds.
# Any failure, any 5xx, or an "unhandled error" line in the server's log fails the run (about 3-5 min
# on two cores).
#
# The server is `python -m service` on a free loopback port with a temporary data directory and one
# admin key; schema-valid frames carry real face photos (tests/hardening/real_faces.py), so a bound
# the document lacks shows as a refused schema-valid request instead of hiding behind "not an image".
set -euo pipefail
cd "$(dirname "$0")/.."

SEEDS=(1 4242 90001)
PY=.venv/bin/python
WORK=$(mktemp -d)
PORT=$($PY -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')

mapfile -t NEW_KEY < <(.venv/bin/activeface new-key --id fuzz-admin --role admin)  # the key, its line
export ACTIVEFACE_FUZZ_KEY=${NEW_KEY[0]}
LINE=${NEW_KEY[1]}

OMP_NUM_THREADS=1 ACTIVEFACE_DATA_DIR="$WORK/data" ACTIVEFACE_API_KEYS="[\"$LINE\"]" ACTIVEFACE_THREADS=1 \
  ACTIVEFACE_LOG_LEVEL=WARNING $PY -m service --host 127.0.0.1 --port "$PORT" >"$WORK/server.log" 2>&1 &
SERVER=$!
trap 'kill "$SERVER" 2>/dev/null; wait "$SERVER" 2>/dev/null || true; rm -rf "$WORK"' EXIT

for _ in $(seq 120); do
  curl -sf "http://127.0.0.1:$PORT/readyz" >/dev/null && break
  kill -0 "$SERVER" 2>/dev/null || { cat "$WORK/server.log"; exit 2; }
  sleep 0.5
done

status=0
for seed in "${SEEDS[@]}"; do
  echo "--- schemathesis, seed $seed"
  SCHEMATHESIS_HOOKS=tests.hardening.schemathesis_hooks OMP_NUM_THREADS=1 \
    .venv/bin/schemathesis --config-file .ci/schemathesis.toml run "http://127.0.0.1:$PORT/openapi.json" \
    --max-examples 25 --seed "$seed" --workers 2 --no-color || status=1
done

if grep -q '"unhandled error"' "$WORK/server.log"; then
  echo "the server logged unhandled errors:"
  grep '"unhandled error"' "$WORK/server.log" | head -n 20
  status=1
fi
exit "$status"
