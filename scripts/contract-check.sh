#!/usr/bin/env bash
# The OpenAPI document against the running service: schemathesis with every check
# (`--checks all`) on a fresh `phaseshift serve` with the shipped models, on a free loopback
# port, with a temporary data directory and an API key; then a Python client generated from
# the served document (openapi-python-client) is compiled and driven against the same service
# (scripts/client_smoke.py). Exits non-zero on any failure.
#
#   scripts/contract-check.sh [BIN]        (BIN defaults to target/release/phaseshift)
#
# CONTRACT_EXAMPLES (default 60) bounds the generated cases per operation and phase;
# CONTRACT_SEED (default 1) makes a run repeatable. Needs schemathesis (`st`, from
# `pip install schemathesis`), openapi-python-client (`pip install openapi-python-client`) and
# curl. What the fuzzer is told beyond the document (the
# statuses a rule JSON Schema cannot state may answer) is in schemathesis.toml.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-target/release/phaseshift}
ST=${ST:-st}
GEN=${GEN:-openapi-python-client}
PYTHON=${PYTHON:-python3}
EXAMPLES=${CONTRACT_EXAMPLES:-60}
SEED=${CONTRACT_SEED:-1}
KEY=contract-key
DIR=$(mktemp -d)
PORT=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
URL=http://127.0.0.1:$PORT
RUST_LOG=warn "$BIN" serve --no-grpc --addr 127.0.0.1:$PORT --data-dir "$DIR/data" --models-dir models --api-keys $KEY > "$DIR/serve.log" 2>&1 &
PID=$!
trap 'kill $PID 2> /dev/null || true; rm -rf "$DIR"' EXIT
for _ in $(seq 300); do curl -fs $URL/health > /dev/null && break; sleep 0.2; done
curl -fs $URL/health > /dev/null || { echo "the service did not start:" >&2; cat "$DIR/serve.log" >&2; exit 1; }

status=0
# One worker: with two, schemathesis's coverage phase sometimes fails inside schemathesis itself
# (a KeyError in its own generation cache, a "Runtime Error" with no request behind it).
"$ST" run "$URL/openapi.json" --checks all -H "Authorization: Bearer $KEY" \
    --max-examples "$EXAMPLES" --seed "$SEED" --workers 1 --exclude-deprecated --no-color || status=$?
if ! kill -0 $PID 2> /dev/null; then
    echo "the service died during the run:" >&2
    cat "$DIR/serve.log" >&2
    exit 1
fi
[ $status -eq 0 ] || exit $status

# A client generated from the document compiles and talks to the service.
curl -fs $URL/openapi.json > "$DIR/openapi.json"
"$GEN" generate --path "$DIR/openapi.json" --output-path "$DIR/client/phaseshift_client" --meta none > "$DIR/generate.log" 2>&1 \
    || { cat "$DIR/generate.log" >&2; exit 1; }
# openapi-python-client 0.29 types an operation with several request content types (JSON or
# multipart/form-data, as POST /v1/sites) as `A | B | Unset` without importing `Unset`: add the
# import where a module uses the name and lacks it, and say so.
grep -rlw Unset "$DIR/client/phaseshift_client/api" | while read -r f; do
    if ! grep -q "import.*\bUnset\b" "$f"; then
        sed -i 's/^from \.\.\.types import UNSET, Response$/from ...types import UNSET, Response, Unset/' "$f"
        echo "generated client: added the missing Unset import to ${f#"$DIR/client/"}"
    fi
done
"$PYTHON" -m compileall -q "$DIR/client/phaseshift_client"
"$PYTHON" scripts/client_smoke.py "$DIR/client" "$URL" $KEY
