//! The accept loop's bounds (`server/src/listener.rs`): idle and slow sockets are closed, the
//! connection limit queues instead of failing, 300 idle sockets do not stop `/healthz` or
//! SIGTERM, and `/readyz` answers 503 while the server drains.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use crate::harness::Server;

/// Reads until EOF or `timeout`: true when the server closed the connection.
fn closed_within(stream: &mut TcpStream, timeout: Duration) -> bool {
    let deadline = Instant::now() + timeout;
    let mut buf = [0u8; 1024];
    while Instant::now() < deadline {
        stream
            .set_read_timeout(Some(Duration::from_millis(200)))
            .expect("read timeout");
        match stream.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return true,
        }
    }
    false
}

/// One HTTP/1.1 GET on a new connection; the status code, or `None` on no answer within
/// `timeout`.
fn get_status(addr: &str, path: &str, timeout: Duration) -> Option<u16> {
    let mut s = TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(timeout)).ok()?;
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").as_bytes())
        .ok()?;
    let mut head = [0u8; 12];
    s.read_exact(&mut head).ok()?;
    std::str::from_utf8(&head[9..12]).ok()?.parse().ok()
}

#[test]
fn idle_and_slow_sockets_are_closed() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = Server::start(
        dir.path(),
        &["limits.idle_timeout_s=1", "limits.header_read_timeout_s=1"],
    );
    // A socket that never sends a byte, and one that sends its headers a byte at a time.
    let mut silent = TcpStream::connect(&s.addr).expect("connect");
    let mut slow = TcpStream::connect(&s.addr).expect("connect");
    slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .expect("write");
    let dripping = {
        let mut slow = slow.try_clone().expect("clone");
        std::thread::spawn(move || {
            for _ in 0..40 {
                if slow.write_all(b"X").is_err() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(250));
            }
        })
    };
    // A kept-alive connection after one answered request.
    let mut kept = TcpStream::connect(&s.addr).expect("connect");
    kept.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .expect("write");
    let mut answer = [0u8; 12];
    kept.read_exact(&mut answer).expect("healthz answered");
    assert_eq!(&answer[9..12], b"200");

    assert!(
        closed_within(&mut silent, Duration::from_secs(6)),
        "a silent socket stays open past limits.idle_timeout_s"
    );
    assert!(
        closed_within(&mut slow, Duration::from_secs(6)),
        "a slow header stays open past limits.header_read_timeout_s"
    );
    assert!(
        closed_within(&mut kept, Duration::from_secs(6)),
        "an idle keep-alive connection stays open past limits.idle_timeout_s"
    );
    let _ = dripping.join();
    assert_eq!(
        get_status(&s.addr, "/healthz", Duration::from_secs(5)),
        Some(200)
    );
}

/// HTTP/2 (gRPC's transport) is under the header-read timeout too: a client that sends the
/// connection preface and then a SETTINGS frame a byte at a time is dropped after
/// `limits.header_read_timeout_s`, long before the idle timeout.
#[test]
fn a_slow_http2_preface_is_dropped() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = Server::start(
        dir.path(),
        &[
            "limits.idle_timeout_s=120",
            "limits.header_read_timeout_s=1",
        ],
    );
    let mut slow = TcpStream::connect(&s.addr).expect("connect");
    slow.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n")
        .expect("preface");
    // An empty SETTINGS frame (length 0, type 4, flags 0, stream 0), one byte per 300 ms.
    let frame = [0u8, 0, 0, 4, 0, 0, 0, 0, 0];
    let dripping = {
        let mut slow = slow.try_clone().expect("clone");
        std::thread::spawn(move || {
            for b in frame.iter().cycle().take(60) {
                if slow.write_all(&[*b]).is_err() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(300));
            }
        })
    };
    let t = Instant::now();
    assert!(
        closed_within(&mut slow, Duration::from_secs(8)),
        "a dribbled HTTP/2 preface stays open past limits.header_read_timeout_s"
    );
    assert!(t.elapsed() < Duration::from_secs(8));
    let _ = dripping.join();
    assert_eq!(
        get_status(&s.addr, "/healthz", Duration::from_secs(5)),
        Some(200)
    );
}

#[test]
fn the_connection_limit_queues_new_connections() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = Server::start(
        dir.path(),
        &["limits.max_connections=3", "limits.idle_timeout_s=30"],
    );
    let held: Vec<TcpStream> = (0..3)
        .map(|_| TcpStream::connect(&s.addr).expect("connect"))
        .collect();
    std::thread::sleep(Duration::from_millis(300));
    // The fourth connection waits in the backlog: no answer while the three are held ...
    let mut waiting = TcpStream::connect(&s.addr).expect("the kernel still accepts");
    waiting
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .expect("write");
    waiting
        .set_read_timeout(Some(Duration::from_secs(1)))
        .expect("timeout");
    let mut head = [0u8; 12];
    assert!(
        waiting.read_exact(&mut head).is_err(),
        "served beyond limits.max_connections"
    );
    // ... and is served as soon as one of them closes.
    drop(held);
    waiting
        .set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    waiting
        .read_exact(&mut head)
        .expect("served once a slot is free");
    assert_eq!(&head[9..12], b"200");
}

#[test]
fn three_hundred_idle_sockets_block_neither_healthz_nor_sigterm() {
    let dir = tempfile::tempdir().expect("tempdir");
    // A soft open-file limit of 256, a common default: the server raises it to the hard limit.
    let mut s = Server::start_with_soft_open_files(dir.path(), &["jobs.shutdown_grace_s=2"], 256);
    let idle: Vec<TcpStream> = (0..300)
        .map(|_| TcpStream::connect(&s.addr).expect("connect"))
        .collect();
    let started = Instant::now();
    assert_eq!(
        get_status(&s.addr, "/healthz", Duration::from_secs(10)),
        Some(200)
    );
    println!(
        "/healthz with 300 idle sockets open: {:.1} ms",
        started.elapsed().as_secs_f64() * 1e3
    );
    let started = Instant::now();
    assert!(s.terminate(), "graceful shutdown exits 0");
    let took = started.elapsed();
    println!("SIGTERM with 300 idle sockets open: {took:?}");
    // The drain lasts at most max(jobs.shutdown_grace_s, 5 s); the margin is for a loaded
    // machine.
    assert!(took < Duration::from_secs(15), "SIGTERM took {took:?}");
    drop(idle);
}

#[test]
fn readyz_answers_503_while_draining() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut s = Server::start(dir.path(), &["jobs.shutdown_grace_s=3"]);
    assert_eq!(
        get_status(&s.addr, "/readyz", Duration::from_secs(5)),
        Some(200)
    );
    // A stalled request keeps the drain going.
    let mut stalled = TcpStream::connect(&s.addr).expect("connect");
    stalled
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        .expect("write");
    std::thread::sleep(Duration::from_millis(200));
    s.signal_term();
    // Past the moment the signal is handled: the drain has begun.
    std::thread::sleep(Duration::from_millis(500));
    let deadline = Instant::now() + Duration::from_secs(2);
    let mut seen = None;
    while Instant::now() < deadline {
        seen = get_status(&s.addr, "/readyz", Duration::from_secs(1));
        if seen == Some(503) {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(seen, Some(503), "readiness during the drain");
    assert!(s.wait_exit(), "graceful shutdown exits 0");
    drop(stalled);
}

/// A unary gRPC request whose message never arrives (headers, then two bytes of the 5-byte
/// frame header) is answered DEADLINE_EXCEEDED after `limits.request_timeout_s`, instead of
/// holding the request open for as long as the client wants.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_grpc_message_gets_deadline_exceeded() {
    let dir = tempfile::tempdir().expect("tempdir");
    let key = crate::harness::key(dir.path(), "acme", false);
    let s = Server::start(
        dir.path(),
        &["limits.request_timeout_s=1", "limits.idle_timeout_s=120"],
    );
    let tcp = tokio::net::TcpStream::connect(&s.addr)
        .await
        .expect("connect");
    let (client, conn) = h2::client::handshake(tcp).await.expect("h2 handshake");
    tokio::spawn(conn);
    let mut client = client.ready().await.expect("ready");
    let req = http::Request::builder()
        .method("POST")
        .uri(format!("http://{}/colabsfm.v1.MapService/ListMaps", s.addr))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .header("authorization", format!("Bearer {key}"))
        .body(())
        .expect("request");
    let (response, mut body) = client.send_request(req, false).expect("send");
    body.send_data(axum::body::Bytes::from_static(&[0, 0]), false)
        .expect("partial frame");
    let t = Instant::now();
    let response = tokio::time::timeout(Duration::from_secs(10), response)
        .await
        .expect("an answer within 10 s")
        .expect("response");
    // tonic answers errors as trailers-only responses: grpc-status in the headers.
    let status = response
        .headers()
        .get("grpc-status")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    let mut resp_body = response.into_body();
    let trailers = if status.is_none() {
        while resp_body.data().await.is_some() {}
        resp_body.trailers().await.ok().flatten()
    } else {
        None
    };
    let status = status.or_else(|| {
        trailers
            .as_ref()
            .and_then(|t| t.get("grpc-status"))
            .and_then(|v| v.to_str().ok())
            .map(str::to_string)
    });
    assert_eq!(status.as_deref(), Some("4"), "DEADLINE_EXCEEDED");
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
}
