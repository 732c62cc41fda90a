#!/usr/bin/env bash
# Resident memory of the service across site registrations and evaluate jobs, read from
# /proc/<pid>/status (VmRSS now, VmHWM the peak), printed after each step.
#
#   scripts/memory-probe.sh [BIN]          (BIN defaults to target/release/phaseshift)
#
# Generates with SUMO one 60-minute benchmark site (s7) and five 30-minute ones (the paper's five
# sites, seed 11) under $PROBE_DIR (default: a temporary directory), starts the service on a free
# loopback port with a fresh data directory, then:
#   1. registers the 60-minute site (multipart, SUMO FCD parquet + tls) and waits for induction;
#   2. registers the five 30-minute sites, waits for each induction, runs an `evaluate` job per site;
#   3. registers the five again under new ids (more of the same must not grow the figure).
# Needs `sumo` on PATH (pip install eclipse-sumo) and curl, python3.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-target/release/phaseshift}
DIR=${PROBE_DIR:-$(mktemp -d)}
KEY=probe-key
PORT=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
URL=http://127.0.0.1:$PORT
[ -d "$DIR/b60/s7" ] || "$BIN" bench generate --out "$DIR/b60" --sites s7 --minutes 60 > /dev/null
[ -d "$DIR/b30/s22" ] || "$BIN" bench generate --out "$DIR/b30" --minutes 30 --seed 11 > /dev/null
rm -rf "$DIR/state"
"$BIN" serve --no-grpc --addr 127.0.0.1:$PORT --data-dir "$DIR/state" --api-keys $KEY > "$DIR/serve.log" 2>&1 &
PID=$!
trap 'kill $PID 2> /dev/null || true' EXIT
for _ in $(seq 100); do curl -fs $URL/ready > /dev/null && break; sleep 0.2; done

mem() { # label
    awk -v label="$1" '/^VmRSS/ {rss=$2} /^VmHWM/ {hwm=$2} END {printf "%-48s VmRSS %4d MiB   VmHWM %4d MiB\n", label, rss/1024, hwm/1024}' /proc/$PID/status
}
wait_job() { # job id
    for _ in $(seq 1800); do
        state=$(curl -fs $URL/v1/jobs/$1 | python3 -c 'import json,sys; print(json.load(sys.stdin)["state"])')
        case $state in succeeded) return 0 ;; failed|cancelled) echo "job $1 $state" >&2; curl -s $URL/v1/jobs/$1 >&2; return 1 ;; esac
        sleep 0.5
    done
    echo "job $1 timed out" >&2; return 1
}
# The benchmark's SUMO vehicle types (r1_* for the four-leg sites, r2_* for s22).
CLASSES=$(python3 -c 'import json; print(json.dumps({f"r{r}_{t}": c for r in (1, 2) for t, c in
    [("car", "car"), ("truck", "truck"), ("bus", "bus"), ("moto", "motorcycle"), ("ped", "pedestrian")]}))')
register() { # site id, site directory
    local job
    job=$(curl -fs -H "Authorization: Bearer $KEY" -F site_id=$1 -F format=sumo -F "classes=$CLASSES" \
        -F fcd=@$2/sumo/fcd.parquet -F tls=@$2/sumo/tls.xml $URL/v1/sites \
        | python3 -c 'import json,sys; print(json.load(sys.stdin)["job"]["id"])')
    wait_job "$job"
}
evaluate() { # site id
    local job
    job=$(curl -fs -H "Authorization: Bearer $KEY" -H 'content-type: application/json' \
        -d "{\"kind\": \"evaluate\", \"params\": {\"site_id\": \"$1\", \"max_windows\": 100}}" $URL/v1/jobs \
        | python3 -c 'import json,sys; print(json.load(sys.stdin)["id"])')
    wait_job "$job"
}

mem "started (shipped models imported)"
register probe60 "$DIR/b60/s7"
mem "one 60-minute site registered and induced"
for round in a b; do
    for s in s7 s8 s9 s10 s22; do
        register probe30$round-$s "$DIR/b30/$s"
        evaluate probe30$round-$s
    done
    mem "five 30-minute sites registered and evaluated ($round)"
done
