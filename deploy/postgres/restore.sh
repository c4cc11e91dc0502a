#!/usr/bin/env bash
# Restores a backup made by deploy/postgres/backup.sh into a new, empty database:
#   deploy/postgres/restore.sh FILE postgres://USER@HOST:PORT/DATABASE
# Create the database first (`createdb`, or your operator's manifest). It refuses a database
# that already has tables, so it never mixes a backup into live data; the migrations table comes
# with the backup, so `colabsfm serve` on the restored database applies only newer migrations.
# Check the result with `colabsfm admin --database-url URL check` before pointing replicas at it.
set -euo pipefail
[ $# -eq 2 ] || { echo "usage: $0 FILE DATABASE_URL" >&2; exit 2; }
file=$1 url=$2
[ -f "$file" ] || { echo "no backup at $file" >&2; exit 1; }
tools=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1 || true)
export PATH="$PATH${tools:+:$tools}"
tables=$(psql -X -q -At --dbname="$url" \
    -c "SELECT COUNT(*) FROM information_schema.tables WHERE table_schema = 'public'")
[ "$tables" = 0 ] || {
    echo "the database has $tables tables: restore into a new, empty database" >&2
    exit 1
}
pg_restore --no-owner --exit-on-error --single-transaction --dbname="$url" "$file"
echo "restored $file"
