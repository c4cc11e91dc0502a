#!/usr/bin/env bash
# Online backup of a colabsfm PostgreSQL database, beside running replicas:
#   deploy/postgres/backup.sh postgres://USER@HOST:PORT/DATABASE FILE
# pg_dump reads one consistent snapshot (a repeatable-read transaction) while the replicas keep
# writing; FILE is pg_dump's custom format (compressed, restorable table by table). It refuses
# an existing FILE, as `colabsfm admin backup` does, and writes it readable by its owner only.
# The password, if any, comes from PGPASSWORD or ~/.pgpass rather than the URL.
set -euo pipefail
[ $# -eq 2 ] || { echo "usage: $0 DATABASE_URL FILE" >&2; exit 2; }
url=$1 file=$2
[ ! -e "$file" ] || { echo "$file exists: a backup never overwrites a file" >&2; exit 1; }
tools=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1 || true)
export PATH="$PATH${tools:+:$tools}"
umask 077
pg_dump --format=custom --no-owner --file="$file.partial" --dbname="$url"
mv "$file.partial" "$file"
echo "backed up to $file ($(stat -c %s "$file") bytes)"
