#!/usr/bin/env bash
# Prints the URL (no database part) of a PostgreSQL server for the tests that run on PostgreSQL
# (scripts/test.sh). Uses $COLABSFM_TEST_POSTGRES, else the server at 127.0.0.1:5432, when one
# answers; else starts a throwaway cluster in target/postgres (port 55432, trust auth, listening
# on 127.0.0.1 only) with the installed PostgreSQL binaries, installing Debian's `postgresql`
# package first when there are none (needs root). Drops the databases earlier test runs left
# (colabsfm_test_*).
set -euo pipefail
cd "$(dirname "$0")/.."
url="${COLABSFM_TEST_POSTGRES:-postgres://postgres@127.0.0.1:5432}"
ready() { pg_isready -q -d "$1/postgres" 2>/dev/null; }

if ! command -v pg_isready >/dev/null || ! ready "$url"; then
    bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1 || true)
    if [ -z "$bin" ]; then
        echo "installing Debian's postgresql (no PostgreSQL binaries found)" >&2
        apt-get update -q >&2
        DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >&2
        bin=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n 1)
    fi
    export PATH="$bin:$PATH"
    port=55432
    url="postgres://postgres@127.0.0.1:$port"
    if ! ready "$url"; then
        dir="$PWD/target/postgres"
        rm -rf "$dir" && mkdir -p "$dir"
        # initdb and postgres refuse to run as root: run them as the postgres user then.
        as=()
        if [ "$(id -u)" = 0 ]; then
            chown postgres "$dir"
            as=(runuser -u postgres --)
        fi
        "${as[@]}" initdb -D "$dir/data" -U postgres --auth=trust >"$dir/initdb.log"
        "${as[@]}" pg_ctl -D "$dir/data" -l "$dir/server.log" -w \
            -o "-p $port -c listen_addresses=127.0.0.1 -k $dir -c max_connections=200" start >&2
    fi
fi

psql -X -q -At -d "$url/postgres" \
    -c "SELECT datname FROM pg_database WHERE datname LIKE 'colabsfm\_test\_%'" |
    while read -r db; do
        psql -X -q -d "$url/postgres" -c "DROP DATABASE IF EXISTS \"$db\"" >/dev/null
    done
echo "$url"
