#!/usr/bin/env bash
# Starts the servers a scaled deployment runs on, on loopback, for the scale-out test and for trying
# two replicas by hand: PostgreSQL (a throwaway cluster, trust auth) and an S3-compatible server
# (moto, from PyPI: pip install 'moto[server]'). Prints the environment to export:
#
#   eval "$(scripts/scaleout-services.sh)"      # then: cargo test --release --test scaleout
#
# Idempotent: servers already answering on the ports are left as they are.
# Usage: scripts/scaleout-services.sh [STATE_DIR]   (ports: PG_PORT, default 55432; S3_PORT, 59000)
set -euo pipefail
dir=${1:-/tmp/phaseshift-scaleout}
pg_port=${PG_PORT:-55432}
s3_port=${S3_PORT:-59000}
mkdir -p "$dir"

initdb=$(command -v initdb || ls /usr/lib/postgresql/*/bin/initdb 2>/dev/null | sort -V | tail -1 || true)
[ -x "$initdb" ] || { echo "initdb not found: apt-get install postgresql" >&2; exit 1; }
bin=$(dirname "$initdb")
# PostgreSQL refuses to run as root: run it as the postgres user then.
as_pg() { if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi; }
if [ "$(id -u)" = 0 ]; then chown postgres "$dir"; fi

if ! (echo > "/dev/tcp/127.0.0.1/$pg_port") 2>/dev/null; then
    if [ ! -f "$dir/pg/PG_VERSION" ]; then
        as_pg "$bin/initdb" -D "$dir/pg" -U postgres --auth=trust > "$dir/initdb.log"
    fi
    as_pg "$bin/pg_ctl" -D "$dir/pg" -l "$dir/pg.log" -w \
        -o "-p $pg_port -k $dir -c listen_addresses=127.0.0.1 -c max_connections=200 -c fsync=off" start > /dev/null
fi

if ! (echo > "/dev/tcp/127.0.0.1/$s3_port") 2>/dev/null; then
    setsid nohup python3 -m moto.server -H 127.0.0.1 -p "$s3_port" > "$dir/moto.log" 2>&1 < /dev/null &
    for _ in $(seq 1 100); do
        (echo > "/dev/tcp/127.0.0.1/$s3_port") 2>/dev/null && break
        sleep 0.1
    done
    (echo > "/dev/tcp/127.0.0.1/$s3_port") 2>/dev/null || { echo "moto did not start: $(cat "$dir/moto.log")" >&2; exit 1; }
fi

echo "export PHASESHIFT_TEST_POSTGRES_URL=postgres://postgres@127.0.0.1:$pg_port/postgres"
echo "export PHASESHIFT_TEST_S3_ENDPOINT=http://127.0.0.1:$s3_port"
