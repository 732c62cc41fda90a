#!/usr/bin/env bash
# The scaled deployment on one machine without Docker: PostgreSQL and an S3-compatible server on
# loopback (scripts/scaleout-services.sh), a bucket, and two replicas of `phaseshift serve` on
# ports 8081 and 8082 sharing them, each with its own data directory (its cache) under STATE_DIR.
# The shipped models are imported into the bucket by whichever replica starts first.
#
#   cargo build --release && scripts/scaleout-local.sh      # Ctrl-C stops the two replicas
#
# Put any HTTP load balancer in front of the two ports (docker/nginx.conf is one).
set -euo pipefail
cd "$(dirname "$0")/.."
state=${1:-/tmp/phaseshift-scaleout}
eval "$(scripts/scaleout-services.sh "$state")"
bucket=phaseshift
curl -s -o /dev/null -X PUT "$PHASESHIFT_TEST_S3_ENDPOINT/$bucket"
psql "$PHASESHIFT_TEST_POSTGRES_URL" -qtc "SELECT 1 FROM pg_database WHERE datname = 'phaseshift'" | grep -q 1 \
    || psql "$PHASESHIFT_TEST_POSTGRES_URL" -qc "CREATE DATABASE phaseshift"

export PHASESHIFT_DATABASE_URL=${PHASESHIFT_TEST_POSTGRES_URL%/*}/phaseshift
export PHASESHIFT_OBJECT_STORE_URL=s3://$bucket/registry
export AWS_ENDPOINT=$PHASESHIFT_TEST_S3_ENDPOINT AWS_ALLOW_HTTP=true AWS_REGION=us-east-1
export AWS_ACCESS_KEY_ID=${AWS_ACCESS_KEY_ID:-test} AWS_SECRET_ACCESS_KEY=${AWS_SECRET_ACCESS_KEY:-test}
pids=()
trap 'kill "${pids[@]}" 2> /dev/null' EXIT
for replica in a:8081 b:8082; do
    name=${replica%%:*} port=${replica##*:}
    target/release/phaseshift serve --addr "127.0.0.1:$port" --grpc-addr "127.0.0.1:$((port + 42000))" \
        --data-dir "$state/replica-$name" --replica-id "replica-$name" &
    pids+=($!)
done
echo "replicas on http://127.0.0.1:8081 and http://127.0.0.1:8082, gRPC on 50081 and 50082 (database $PHASESHIFT_DATABASE_URL, objects $PHASESHIFT_OBJECT_STORE_URL)" >&2
wait
