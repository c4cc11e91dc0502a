#!/usr/bin/env python3
"""The hardening campaign: hostile requests against a fresh `colabsfm serve` on loopback.

    python3 deploy/campaign.py [--bin PATH]   # default: target/release/colabsfm (builds it)

Starts a server on a throwaway data folder with two tenants (A and B, a user key each), runs
each abuse case of the hardening issues against it over HTTP/1.1, and prints one table row per
case: what a well-behaved server answers, what this one answered, and whether they match.
Also checks that the store is unchanged by the refused uploads (`GET /maps` of both tenants) and
that a server refusing all work, or spawning thousands of threads, does not start. Exits 1 when
a case does not match. Standard library only. Not here, and where they are checked instead:
fair claims across tenants and inline registration clouds taking upload slots (e2e tests in
`tests/e2e/`), the kill -9 campaign (`benchmarks/chaos.sh`), the soak (`benchmarks/soak.sh`),
the resident set after load (`benchmarks/idle_rss.sh`).
"""

import argparse
import http.client
import io
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PORT = int(os.environ.get("PORT", "50673"))


def ply_double(points, faces=None):
    """A binary PLY of `double` vertices; `faces` declares a face element (and writes none)."""
    head = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property double x\nproperty double y\nproperty double z\n"
    )
    if faces is not None:
        head += f"element face {faces}\nproperty list uchar int vertex_indices\n"
    head += "end_header\n"
    body = b"".join(struct.pack("<ddd", *p) for p in points)
    return head.encode() + body


def grid(n, scale=1.0):
    return [((i % 17) * scale, (i // 17 % 13) * scale, (i // 221) * scale) for i in range(n)]


class Server:
    def __init__(self, binary, data, *sets, env=None):
        args = [binary, "serve", "--data-dir", data, "--listen", f"127.0.0.1:{PORT}"]
        for kv in sets:
            args += ["--set", kv]
        self.log = open(os.path.join(data, "serve.log"), "w")
        self.proc = subprocess.Popen(
            args, stdout=self.log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}
        )

    def wait_listening(self, seconds=20):
        deadline = time.time() + seconds
        while time.time() < deadline:
            if self.proc.poll() is not None:
                return False
            try:
                socket.create_connection(("127.0.0.1", PORT), timeout=0.2).close()
                return True
            except OSError:
                time.sleep(0.1)
        return False

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def request(method, path, key=None, body=None, headers=None, timeout=30):
    c = http.client.HTTPConnection("127.0.0.1", PORT, timeout=timeout)
    h = dict(headers or {})
    if key:
        h["authorization"] = f"Bearer {key}"
    c.request(method, path, body=body, headers=h)
    r = c.getresponse()
    data = r.read()
    c.close()
    try:
        parsed = json.loads(data) if data else {}
    except ValueError:
        parsed = {"raw": data[:200].decode(errors="replace")}
    return r.status, parsed, dict(r.getheaders())


def detail(parsed):
    return str(parsed.get("detail") or parsed.get("message") or parsed)[:90]


def stalled_upload(key, results, hold):
    """Sends an upload's headers and one body byte, then waits `hold` seconds."""
    s = socket.create_connection(("127.0.0.1", PORT))
    s.sendall(
        (
            f"POST /v1/maps?format=ply HTTP/1.1\r\nhost: x\r\nauthorization: Bearer {key}\r\n"
            "content-length: 1000000\r\n\r\np"
        ).encode()
    )
    results.append(s)
    time.sleep(hold)


def begin_upload(key):
    """Opens an upload of 1 000 000 declared bytes and sends its first 4; the socket and when."""
    s = socket.create_connection(("127.0.0.1", PORT))
    start = time.time()
    s.sendall(
        (
            f"POST /v1/maps?format=ply HTTP/1.1\r\nhost: x\r\nauthorization: Bearer {key}\r\n"
            "content-length: 1000000\r\n\r\nply\n"
        ).encode()
    )
    return s, start


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=os.path.join(ROOT, "target/release/colabsfm"))
    args = ap.parse_args()
    if not os.environ.get("CAMPAIGN_NO_BUILD"):
        subprocess.run(["cargo", "build", "--release", "-q", "--bin", "colabsfm"], cwd=ROOT, check=True)
    binary = args.bin
    work = tempfile.mkdtemp(prefix="colabsfm-campaign-")

    def key(tenant):
        out = subprocess.run(
            [binary, "admin", "--data-dir", work, "create-key", tenant, "--create-tenant"],
            capture_output=True, text=True, check=True,
        )
        return out.stdout.strip().splitlines()[-1].split()[-1]

    a, b = key("tenant-a"), key("tenant-b")
    rows = []

    def case(name, expected, got, note=""):
        rows.append((name, str(expected), str(got), str(got) == str(expected), note))

    server = Server(
        binary, work,
        "merge.auto=false", "limits.request_timeout_s=3", "limits.max_watchers_per_tenant=4",
        "limits.min_body_grace_s=1",
        'http.cors_allowed_origins=["https://console.example"]',
    )
    if not server.wait_listening():
        print(open(os.path.join(work, "serve.log")).read())
        sys.exit("the server did not start")
    try:
        st, p, _ = request("POST", "/v1/maps?format=ply&name=big", a, ply_double(grid(300) + [(1e39, 0, 0)]))
        case("vertex at 1e39 (double PLY)", 400, st, detail(p))
        st, p, _ = request("POST", "/v1/maps?format=ply&name=tiny", a, ply_double(grid(3000, 1e-300)))
        case("3 000 points scaled by 1e-300", 400, st, detail(p))
        st, p, _ = request("POST", "/v1/maps?format=ply&name=faces", a, ply_double(grid(300), faces=10**9))
        case("face count 10^9, file cut after the vertices", 400, st, detail(p))
        st, p, _ = request("POST", "/v1/maps?format=ply&nosuch=1", a, ply_double(grid(300)))
        case("unknown query parameter", 400, st, detail(p))
        st, p, _ = request("POST", "/v1/maps?format=ply&up=0,0,0", a, ply_double(grid(300)))
        case("up=0,0,0", 400, st, detail(p))
        st, p, _ = request("POST", "/v1/maps?format=ply&name=%FF%FE", a, ply_double(grid(300)))
        case("name not UTF-8", 400, st, detail(p))
        st, p, _ = request("GET", "/v1/maps?page_token=m1.2A", a)
        case("page token never issued", 400, st, detail(p))
        st, p, _ = request("DELETE", "/v1/maps", a)
        case("405 in the problem shape", "405 problem", f"{st} {'problem' if 'code' in p else 'empty'}")
        st, p, _ = request("GET", "/v1/maps?name=" + "a" * 9000, a)
        case("request target of 9 KB", "414 problem", f"{st} {'problem' if 'code' in p else 'empty'}", detail(p))
        st, p, _ = request("GET", "/v1/maps", a, headers={f"x-h{i}": "1" for i in range(120)})
        case("120 header fields", "431 problem", f"{st} {'problem' if 'code' in p else 'empty'}", detail(p))
        st, p, _ = request(
            "OPTIONS", "/v1/maps",
            headers={"origin": "https://elsewhere.example", "access-control-request-method": "GET"},
        )
        case("CORS preflight of another origin", 403, st, detail(p))
        st, p, _ = request(
            "POST", "/colabsfm.v1.MapService/GetGraph", b, b"\0\0\0\0\0",
            headers={"content-type": "application/grpc"},
        )
        case("plain gRPC over HTTP/1.1", "400 problem", f"{st} {'problem' if 'code' in p else 'empty'}", detail(p))
        st, p, _ = request("GET", "/v1/graph/events?tenant=x", a)
        case("user key asks for another tenant's events", 403, st, detail(p))

        body = ply_double(grid(400))
        st1, first, _ = request("POST", "/v1/maps?format=ply&name=one", a, body, {"idempotency-key": "k1"})
        st2, p, _ = request("POST", "/v1/maps?format=ply&name=other", a, body, {"idempotency-key": "k1"})
        case("idempotency key reused with another name", "201 then 409", f"{st1} then {st2}", detail(p))

        # Stalled uploads of tenant A take its share of the slots, not B's.
        held = []
        threads = [threading.Thread(target=stalled_upload, args=(a, held, 2.5)) for _ in range(4)]
        for t in threads:
            t.start()
        time.sleep(0.5)
        st_a, p_a, _ = request("POST", "/v1/maps?format=ply&name=a5", a, ply_double(grid(300)))
        st_b, _, _ = request("POST", "/v1/maps?format=ply&name=b1", b, ply_double(grid(300)))
        case("4 stalled uploads of A: A's 5th, B's 1st", "429 and 201", f"{st_a} and {st_b}", detail(p_a))
        for t in threads:
            t.join()
        for s in held:
            s.close()

        # A 408 comes at the timeout (3 s), not after twice it: the body keeps up the minimum
        # rate (1 KiB/s) at 4 KiB/s, so only the timeout ends it.
        s, start = begin_upload(a)
        s.settimeout(0.25)
        reply = ""
        while time.time() - start < 10 and not reply:
            try:
                reply = s.recv(200).decode(errors="replace")
            except socket.timeout:
                try:
                    s.sendall(b"0" * 1024)
                except OSError:
                    break
        took = time.time() - start
        s.close()
        case("slow upload, timeout 3 s", "408 after 3-4 s", f"{reply[9:12]} after 3-4 s"
             if 2.9 <= took < 4 else f"{reply[9:12]} after {took:.1f} s")

        # A body that stalls is cut at the minimum rate once the grace (1 s) has passed.
        s, start = begin_upload(a)
        s.settimeout(10)
        reply = s.recv(200).decode(errors="replace")
        took = time.time() - start
        while True:
            more = s.recv(4096)
            if not more:
                break
            reply += more.decode(errors="replace")
        s.close()
        named = "min_body_bytes_per_s" in reply
        case("stalled body, grace 1 s, 1 KiB/s", "408 within 2 s naming the key",
             f"{reply[9:12]} within 2 s{' naming the key' if named else ''}"
             if took < 2 else f"{reply[9:12]} after {took:.1f} s")

        # Watchers per tenant: the fifth stream of A is refused, B still watches.
        streams = []
        codes = []
        for _ in range(5):
            c = http.client.HTTPConnection("127.0.0.1", PORT, timeout=5)
            c.request("GET", "/v1/graph/events", headers={"authorization": f"Bearer {a}"})
            codes.append(c.getresponse().status)
            streams.append(c)
        cb = http.client.HTTPConnection("127.0.0.1", PORT, timeout=5)
        cb.request("GET", "/v1/graph/events", headers={"authorization": f"Bearer {b}"})
        code_b = cb.getresponse().status
        case("5 event streams of A (limit 4), then one of B", "200x4 429 200",
             f"{'x'.join(str(c) for c in codes[:4]) if len(set(codes[:4])) > 1 else '200x4' if codes[0] == 200 else codes[0]} {codes[4]} {code_b}")
        for c in streams + [cb]:
            c.close()

        _, maps_a, _ = request("GET", "/v1/maps", a)
        _, maps_b, _ = request("GET", "/v1/maps", b)
        names = sorted(m.get("name", "") for m in maps_a.get("maps", []) + maps_b.get("maps", []))
        case("maps stored after all of the above", "['b1', 'one']", names)
    finally:
        server.stop()

    # Configurations that must not start.
    for name, sets, env in [
        ("jobs.workers=100000", ["jobs.workers=100000"], None),
        ("limits.max_upload_bytes=0", ["limits.max_upload_bytes=0"], None),
        ("misspelt COLABSFM_LIMIT__MAX_POINTS", [], {"COLABSFM_LIMIT__MAX_POINTS": "1"}),
    ]:
        data = tempfile.mkdtemp(prefix="colabsfm-campaign-")
        s = Server(binary, data, *sets, env=env)
        try:
            code = s.proc.wait(20)
            case(f"serve with {name}", "exits non-zero", "exits non-zero" if code else "exits 0")
        except subprocess.TimeoutExpired:
            case(f"serve with {name}", "exits non-zero", "keeps running")
            s.stop()

    width = max(len(r[0]) for r in rows)
    print(f"{'case':<{width}}  {'expected':<16}  {'got':<16}  ok")
    for name, expected, got, ok, note in rows:
        print(f"{name:<{width}}  {expected:<16}  {got:<16}  {'yes' if ok else 'NO'}  {note}")
    failed = [r for r in rows if not r[3]]
    print(f"{len(rows) - len(failed)} of {len(rows)} cases as expected")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
