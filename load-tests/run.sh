#!/usr/bin/env bash
# Drives a running PhaseShift service with a real load generator on loopback, bounded in time,
# and prints p50/p99 latency, throughput and error rate of POST /v1/predict, then (when GRPC_URL
# is not `off`) of the same request body through gRPC's phaseshift.v1.PhaseShift/Predict, in the
# same run against the same server.
#
#   load-tests/run.sh [BASE_URL] [DURATION_S] [CONNECTIONS] [REQUEST_JSON] [GRPC_URL]
#
# Defaults: http://127.0.0.1:8080, 20 s, 8 connections, examples/predict.json,
# http://127.0.0.1:50051. REST uses `oha` (cargo install oha) when it is on PATH, else `wrk`
# (apt-get install wrk); gRPC uses examples/grpc_load.rs (built here with cargo).
set -euo pipefail
base=${1:-http://127.0.0.1:8080}
duration=${2:-20}
connections=${3:-8}
body=${4:-examples/predict.json}
grpc=${5:-http://127.0.0.1:50051}
[ -f "$body" ] || { echo "no request body $body" >&2; exit 2; }
curl -fsS "$base/ready" >/dev/null || { echo "$base is not ready" >&2; exit 2; }
if [ "$grpc" != off ]; then
  cargo build --release --quiet --example grpc_load
fi

echo "== REST POST /v1/predict"

if command -v oha >/dev/null; then
  oha -z "${duration}s" -c "$connections" --no-tui --output-format json -m POST \
      -H 'content-type: application/json' -D "$body" "$base/v1/predict" > /tmp/phaseshift-oha.json
  python3 - /tmp/phaseshift-oha.json <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
s = r["summary"]; p = r["latencyPercentiles"]
codes = r.get("statusCodeDistribution", {})
total = sum(codes.values()) + sum(r.get("errorDistribution", {}).values())
bad = total - codes.get("200", 0)
print(f"generator: oha  requests: {total}")
print(f"p50 latency: {p['p50']*1e3:.1f} ms  p99 latency: {p['p99']*1e3:.1f} ms")
print(f"throughput: {s['requestsPerSec']:.1f} req/s  error rate: {bad / max(total, 1) * 100:.2f} %")
PY
else
  command -v wrk >/dev/null || { echo "neither oha nor wrk is installed" >&2; exit 2; }
  script=$(mktemp --suffix .lua)
  trap 'rm -f "$script"' EXIT
  python3 - "$body" > "$script" <<'PY'
import json, sys
body = open(sys.argv[1]).read()
print('wrk.method = "POST"')
print('wrk.headers["Content-Type"] = "application/json"')
print('wrk.body = ' + json.dumps(body))
print('''
done = function(summary, latency, requests)
  local errors = summary.errors.connect + summary.errors.read + summary.errors.write
               + summary.errors.status + summary.errors.timeout
  io.write(string.format("generator: wrk  requests: %d\\n", summary.requests))
  io.write(string.format("p50 latency: %.1f ms  p99 latency: %.1f ms\\n",
    latency:percentile(50) / 1000, latency:percentile(99) / 1000))
  io.write(string.format("throughput: %.1f req/s  error rate: %.2f %%\\n",
    summary.requests / (summary.duration / 1e6), errors / math.max(summary.requests, 1) * 100))
end''')
PY
  wrk -t 2 -c "$connections" -d "${duration}s" --timeout 30s -s "$script" "$base/v1/predict" | tail -3
fi

if [ "$grpc" != off ]; then
  echo "== gRPC phaseshift.v1.PhaseShift/Predict ($grpc)"
  target/release/examples/grpc_load "$grpc" "$duration" "$connections" "$body"
fi
