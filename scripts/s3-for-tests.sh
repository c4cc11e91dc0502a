#!/usr/bin/env bash
# Starts a real S3-protocol server for the object-store tests (scripts/test.sh) and prints the
# environment that points at it, for `eval`: s3s-fs (crates.io, an S3 server over a folder),
# installed once into target/s3s/ with cargo, listening on 127.0.0.1:58014 with its own access
# key, serving bucket `colabsfm-test` from target/s3s/data. A server already answering on that
# port is reused. Nothing outside crates.io is downloaded.
set -euo pipefail
cd "$(dirname "$0")/.."
root="$PWD/target/s3s"
port=58014
bin="$root/bin/s3s-fs"
if [ ! -x "$bin" ]; then
    echo "installing s3s-fs 0.14.1 into $root (once)" >&2
    cargo install --quiet s3s-fs --version 0.14.1 --features binary --root "$root" >&2
fi
if ! (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then
    rm -rf "$root/data" && mkdir -p "$root/data/colabsfm-test"
    setsid "$bin" --host 127.0.0.1 --port "$port" --access-key colabsfm-test \
        --secret-key colabsfm-test-secret "$root/data" >"$root/server.log" 2>&1 < /dev/null &
    for _ in $(seq 100); do
        (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null && break
        sleep 0.1
    done
fi
cat <<VARS
export AWS_ENDPOINT=http://127.0.0.1:$port
export AWS_ALLOW_HTTP=true
export AWS_ACCESS_KEY_ID=colabsfm-test
export AWS_SECRET_ACCESS_KEY=colabsfm-test-secret
export AWS_DEFAULT_REGION=us-east-1
export COLABSFM_TEST_S3=s3://colabsfm-test
VARS
