//! Requests the server must refuse, leaving the store unchanged: malformed maps, upload size and
//! chunk limits, missing / bad keys, and another tenant's maps.

use colabsfm_proto::v1 as pb;
use colabsfm_server::convert;
use prost::Message;

use crate::harness::{
    authed, error_message, http, json, key, map, map_ids, metrics_text, packed_header, ply, pose,
    register_json, scene, upload_grpc, upload_grpc_chunks, upload_grpc_packed, upload_rest, Server,
};

/// Bad input gets the right status and leaves the store unchanged.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_refused_cleanly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let other = key(dir.path(), "globex", false);
    let s = Server::start(
        dir.path(),
        &[
            "jobs.workers=1",
            "limits.max_upload_bytes=2000000",
            "limits.max_chunks=1000",
            "merge.auto=false",
        ],
    );
    let c = http();
    let mut g = s.grpc().await;
    let small = map(1, pose(0)).select(&(0..500).collect::<Vec<_>>());
    let a = upload_grpc(&mut g, &k, "a", &small, false)
        .await
        .expect("upload");
    assert_eq!(map_ids(&c, &s, &k).await.len(), 1);

    // Truncated COLMAP model.
    let rec = model::dataset::synth::generate(&model::dataset::synth::SynthOptions::small(), 3);
    let bin = model::sfm::formats::colmap::to_binary_bytes(&rec).expect("bytes");
    let cut = &bin.points3d[..bin.points3d.len() / 2];
    let tar = colabsfm_server::ingest::tar_files(&[
        ("cameras.bin", &bin.cameras),
        ("images.bin", &bin.images),
        ("points3D.bin", cut),
    ])
    .expect("tar");
    let tar_len = tar.len();
    let r = upload_rest(&c, &s, &k, "name=cut", tar).await;
    assert_eq!(r.status(), 400, "truncated model of {tar_len} bytes");
    let e = json(r).await;
    assert_eq!(e["code"], "invalid_argument");
    assert_eq!(e["type"], "urn:colabsfm:problem:invalid_argument");
    assert_eq!(e["status"], 400);
    assert!(
        e["request_id"].as_str().is_some_and(|id| !id.is_empty()),
        "{e}"
    );
    assert!(
        e["detail"].as_str().unwrap_or("").contains("points3D.bin"),
        "{e}"
    );

    // NaN coordinates (PLY over REST, packed over gRPC) and an empty cloud.
    let nan_ply = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\nnan 1 2\n".to_vec();
    assert_eq!(
        upload_rest(&c, &s, &k, "name=nan", nan_ply).await.status(),
        400
    );
    let mut nan = convert::packed_from_cloud(&small);
    nan.points[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
    let st = upload_grpc_packed(&mut g, &k, nan)
        .await
        .expect_err("NaN refused");
    assert_eq!(st.code(), tonic::Code::InvalidArgument, "{st:?}");
    let st = upload_grpc_packed(&mut g, &k, pb::PackedCloud::default())
        .await
        .expect_err("empty refused");
    assert_eq!(st.code(), tonic::Code::InvalidArgument, "{st:?}");
    // A format number the contract does not have is refused, not detected.
    let msgs = vec![
        pb::UploadMapRequest {
            msg: Some(pb::upload_map_request::Msg::Header(pb::UploadHeader {
                name: "odd".into(),
                format: 99,
                ..Default::default()
            })),
        },
        pb::UploadMapRequest {
            msg: Some(pb::upload_map_request::Msg::Chunk(ply(&small))),
        },
    ];
    let st = g
        .upload_map(authed(tokio_stream::iter(msgs), &k))
        .await
        .expect_err("format 99");
    assert_eq!(st.code(), tonic::Code::InvalidArgument);
    assert!(
        st.message().contains("UploadHeader.format = 99"),
        "{}",
        st.message()
    );

    // Double coordinates the store cannot keep within its precision: a vertex beyond ±1e30
    // (1e39, 1e300, ±1.7e308: finite doubles, infinite as the store's 32-bit offsets) and a
    // cloud so small that its points would collapse into one (3 000 points × 1e-300).
    for far in [1e39, 1e300, 1.7e308, -1.7e308] {
        let mut points: Vec<[f64; 3]> = small.points().iter().map(|p| [p.x, p.y, p.z]).collect();
        points[7] = [far, 0.5, 0.5];
        let r = upload_rest(&c, &s, &k, "name=far", double_ply(&points)).await;
        assert_eq!(r.status(), 400, "{far}");
        let m = error_message(r).await;
        assert!(m.contains("vertex 7 "), "{far}: {m}");
    }
    let tiny: Vec<[f64; 3]> = (0..3000)
        .map(|i| {
            let t = i as f64;
            [1e-300 * t.sin(), 1e-300 * t.cos(), 1e-300 * (0.1 * t).sin()]
        })
        .collect();
    let r = upload_rest(&c, &s, &k, "name=tiny", double_ply(&tiny)).await;
    assert_eq!(r.status(), 400);
    assert!(error_message(r).await.contains("collapse"));

    // A name that is not UTF-8 (percent-encoded bytes), and a long multipart name: 400, not
    // stored lossily or taken as the map's data.
    let r = upload_rest(&c, &s, &k, "name=%FF%FE", ply(&small)).await;
    assert_eq!(r.status(), 400);
    assert!(error_message(r).await.contains("UTF-8"));
    for form in [
        reqwest::multipart::Form::new().text("name", "n".repeat(10_000)),
        reqwest::multipart::Form::new()
            .text("name", "n".repeat(10_000))
            .part(
                "file",
                reqwest::multipart::Part::bytes(ply(&small)).file_name("m.ply"),
            ),
    ] {
        let r = c
            .post(s.http("/maps"))
            .bearer_auth(&k)
            .multipart(form)
            .send()
            .await
            .expect("answered");
        assert_eq!(r.status(), 400);
        let m = error_message(r).await;
        assert!(m.contains("no file") || m.contains("256"), "{m}");
    }

    // Oversized upload: 413 / RESOURCE_EXHAUSTED naming the limit.
    let big_cloud = {
        let s = scene();
        let idx: Vec<usize> = (0..100_000).map(|i| i % s.len()).collect();
        s.select(&idx)
    };
    let big = ply(&big_cloud);
    assert!(big.len() > 2_000_000);
    let big_len = big.len();
    let r = upload_rest(&c, &s, &k, "name=big", big).await;
    assert_eq!(r.status(), 413);
    // The true size of a body with a Content-Length, not the bytes read before the limit.
    let m = error_message(r).await;
    assert!(m.contains("limits.max_upload_bytes"), "{m}");
    assert!(m.contains(&format!("upload of {big_len} bytes")), "{m}");
    // As a multipart upload of 1–2× the limit: the server reads the whole body (it reads on
    // past the limit, up to another limit's worth), so the client, which writes its whole
    // body before reading, gets the 413 rather than a broken pipe. (Loopback socket buffers
    // usually hide that race, so this checks the answer, not the race.)
    let bigger = {
        let s = scene();
        let idx: Vec<usize> = (0..60_000).map(|i| i % s.len()).collect();
        ply(&s.select(&idx))
    };
    assert!(
        bigger.len() > 2_000_000 && bigger.len() < 4_000_000,
        "{}",
        bigger.len()
    );
    let form = reqwest::multipart::Form::new().text("name", "big").part(
        "file",
        reqwest::multipart::Part::bytes(bigger).file_name("big.ply"),
    );
    let r = http()
        .post(s.http("/maps"))
        .bearer_auth(&k)
        .multipart(form)
        .send()
        .await
        .expect("multipart upload answered");
    assert_eq!(r.status(), 413);
    assert!(error_message(r).await.contains("limits.max_upload_bytes"));
    let st = upload_grpc(&mut g, &k, "big", &big_cloud, false)
        .await
        .expect_err("too big");
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);
    assert!(st.message().contains("limits.max_upload_bytes"), "{st:?}");

    // Authentication and tenant scoping.
    // Too many chunks: the small map in 1-byte chunks.
    let bytes = convert::packed_from_cloud(&small).encode_to_vec();
    let st = upload_grpc_chunks(&mut g, &k, &bytes, 1)
        .await
        .expect_err("too many chunks");
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);
    assert!(st.message().contains("limits.max_chunks"), "{st:?}");
    // Names with control characters (NUL, an ANSI escape, CRLF) are refused, naming one.
    for bad in ["a%00b", "%1B%5B31mred", "line%0D%0Abreak"] {
        let r = upload_rest(&c, &s, &k, &format!("format=ply&name={bad}"), ply(&small)).await;
        assert_eq!(r.status(), 400, "{bad}");
        assert!(
            error_message(r).await.contains("control character"),
            "{bad}"
        );
    }
    // Empty messages count too: the whole map in one chunk, then 1 000 empty messages.
    let mut msgs = vec![
        packed_header("empties"),
        pb::UploadMapRequest {
            msg: Some(pb::upload_map_request::Msg::Chunk(bytes.clone())),
        },
    ];
    msgs.extend((0..1000).map(|_| pb::UploadMapRequest { msg: None }));
    let st = g
        .upload_map(authed(tokio_stream::iter(msgs), &k))
        .await
        .expect_err("too many messages");
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);
    assert!(st.message().contains("limits.max_chunks"), "{st:?}");
    // A register body over limits.max_json_bytes is refused naming that key.
    let huge = serde_json::json!({"source_map_id": "m".repeat(70_000), "target_map_id": "x"});
    let r = register_json(&c, &s, &k, &huge).await;
    assert_eq!(r.status(), 413);
    let msg = error_message(r).await;
    assert!(msg.contains("limits.max_json_bytes = 65536"), "{msg}");

    let r = c.get(s.http("/maps")).send().await.expect("no key");
    assert_eq!(r.status(), 401);
    let r = c
        .get(s.http("/maps"))
        .bearer_auth("csfm_not_a_key")
        .send()
        .await
        .expect("bad key");
    assert_eq!(r.status(), 401);
    let r = c
        .get(s.http(&format!("/maps/{}", a.id)))
        .bearer_auth(&other)
        .send()
        .await
        .expect("other tenant");
    assert_eq!(r.status(), 404);
    let r = c
        .get(s.http("/maps/map_doesnotexist"))
        .bearer_auth(&other)
        .send()
        .await
        .expect("missing");
    assert_eq!(r.status(), 404);
    let st = g
        .get_map(authed(pb::GetMapRequest { id: a.id.clone() }, &other))
        .await
        .expect_err("other tenant");
    assert_eq!(st.code(), tonic::Code::NotFound);
    let st = g
        .list_maps(tonic::Request::new(pb::ListMapsRequest::default()))
        .await
        .expect_err("no key");
    assert_eq!(st.code(), tonic::Code::Unauthenticated);
    let r = c
        .delete(s.http(&format!("/maps/{}", a.id)))
        .bearer_auth(&other)
        .send()
        .await
        .expect("delete other");
    assert_eq!(r.status(), 404);
    let r = c
        .post(s.http("/register"))
        .bearer_auth(&other)
        .json(&serde_json::json!({"source_map_id": a.id, "target_map_id": a.id}))
        .send()
        .await
        .expect("register other");
    assert_eq!(r.status(), 404);
    let r = c
        .post(s.http("/register"))
        .bearer_auth(&k)
        .body("{not json")
        .send()
        .await
        .expect("bad json");
    assert_eq!(r.status(), 400);
    let r = c
        .post(s.http("/register?mode=affine"))
        .bearer_auth(&k)
        .json(&serde_json::json!({"source_map_id": a.id, "target_map_id": a.id}))
        .send()
        .await
        .expect("bad mode");
    assert_eq!(r.status(), 400);

    let r = c
        .post(s.http("/register?method=no-such-method"))
        .bearer_auth(&k)
        .json(&serde_json::json!({"source_map_id": a.id, "target_map_id": a.id}))
        .send()
        .await
        .expect("bad method");
    assert_eq!(r.status(), 400);
    assert!(json(r).await["detail"]
        .as_str()
        .unwrap_or("")
        .contains("fpfh"));

    // The store is unchanged and the server healthy.
    assert_eq!(map_ids(&c, &s, &k).await.len(), 1);
    assert_eq!(map_ids(&c, &s, &other).await.len(), 0);
    assert_eq!(
        c.get(s.http("/readyz"))
            .send()
            .await
            .expect("ready")
            .status(),
        200
    );
}

/// Unknown gRPC paths, with quotes or by the hundred, cannot break or grow `/metrics`: they are
/// all counted under `route="unmatched"`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_grpc_paths_do_not_reach_the_metrics_labels() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = Server::start(dir.path(), &[]);
    let c = http();
    let series = |m: &str| {
        m.lines()
            .filter(|l| l.starts_with("colabsfm_requests_total"))
            .count()
    };
    let before = series(&metrics_text(&c, &s).await);
    // gRPC is HTTP/2 (plain gRPC over HTTP/1.1 is refused before any route).
    let h2 = reqwest::Client::builder()
        .http2_prior_knowledge()
        .build()
        .expect("client");
    for i in 0..200 {
        let path = if i == 0 {
            "/q\"x".to_string()
        } else {
            format!("/unknown{i}/Method")
        };
        // reqwest refuses a literal quote in a URL path; the server sees %22 either way.
        let _ = h2
            .post(s.http(&path))
            .header("content-type", "application/grpc")
            .body(Vec::new())
            .send()
            .await
            .expect("request");
    }
    let m = metrics_text(&c, &s).await;
    assert!(!m.contains("unknown"), "{m}");
    assert!(!m.contains("route=\"/q"), "{m}");
    // At most the "unmatched" series (one per status) and /metrics itself are new.
    assert!(
        series(&m) <= before + 3,
        "{} -> {} series:\n{m}",
        before,
        series(&m)
    );
    assert!(
        m.lines().any(|l| l.starts_with("colabsfm_requests_total{protocol=\"grpc\",route=\"unmatched\"")),
        "{m}"
    );
    for line in m.lines().filter(|l| !l.starts_with('#') && !l.is_empty()) {
        let value = line.rsplit(' ').next().unwrap_or_default();
        assert!(
            value.parse::<f64>().is_ok(),
            "unparseable sample line: {line}"
        );
        assert_eq!(
            line.matches('"').count() % 2,
            0,
            "unbalanced quotes: {line}"
        );
    }
}

/// A path no route serves answers a JSON 404 over HTTP (not a gRPC status), an unknown gRPC
/// method UNIMPLEMENTED; a 404 does not echo a long id back.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_paths_answer_404_or_unimplemented() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &[]);
    let c = http();
    for path in ["/", "/nope", "/maps/x/y/z"] {
        let r = c.get(s.http(path)).send().await.expect("GET");
        assert_eq!(r.status(), 404, "{path}");
        assert!(r.headers().get("grpc-status").is_none(), "{path}");
        let msg = error_message(r).await;
        assert!(msg.contains("not found"), "{path}: {msg}");
    }
    // gRPC clients speak HTTP/2: an unknown method is UNIMPLEMENTED.
    let h2 = reqwest::Client::builder()
        .http2_prior_knowledge()
        .build()
        .expect("h2 client");
    let r = h2
        .post(s.http("/colabsfm.v1.MapService/Nope"))
        .header("content-type", "application/grpc")
        .body(Vec::new())
        .send()
        .await
        .expect("POST");
    assert_eq!(
        r.headers().get("grpc-status").and_then(|v| v.to_str().ok()),
        Some("12")
    );
    // Over HTTP/1.1 only gRPC-Web is gRPC (tonic-web): plain gRPC there is a 400 problem
    // saying so (it was an empty body).
    let r = c
        .post(s.http("/colabsfm.v1.MapService/GetGraph"))
        .header("content-type", "application/grpc")
        .body(Vec::new())
        .send()
        .await
        .expect("POST");
    assert_eq!(r.status(), 400);
    let e = json(r).await;
    assert_eq!(e["code"], "grpc_needs_http2", "{e}");
    assert!(
        e["detail"].as_str().is_some_and(|d| d.contains("HTTP/2")),
        "{e}"
    );
    // A path id or a query string that is not UTF-8: the problem-details 400, not axum's plain
    // text.
    for path in ["/maps/%FF", "/maps?name=%FF"] {
        let req = if path.contains('?') {
            c.post(s.http(path))
        } else {
            c.get(s.http(path))
        };
        let r = req
            .bearer_auth(&k)
            .body(Vec::new())
            .send()
            .await
            .expect("request");
        assert_eq!(r.status(), 400, "{path}");
        let ct = r
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        assert_eq!(ct.as_deref(), Some("application/problem+json"), "{path}");
        assert!(!error_message(r).await.is_empty(), "{path}");
    }
    // Long, but within limits.max_uri_bytes (8 KiB; beyond it the answer is 414).
    let long = "m".repeat(6_000);
    let r = c
        .get(s.http(&format!("/maps/{long}")))
        .bearer_auth(&k)
        .send()
        .await
        .expect("GET long id");
    assert_eq!(r.status(), 404);
    let msg = error_message(r).await;
    assert!(
        msg.len() < 200,
        "{} bytes: {}",
        msg.len(),
        &msg[..200.min(msg.len())]
    );
    assert!(msg.contains("6000 bytes"), "{msg}");
}

/// A gRPC message that does not decode (a string field that is not UTF-8) is the client's error:
/// INVALID_ARGUMENT, not INTERNAL.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn undecodable_grpc_messages_are_invalid_arguments() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &[]);
    let h2 = reqwest::Client::builder()
        .http2_prior_knowledge()
        .build()
        .expect("h2 client");
    // GetMapRequest { id (field 1, string) = 0xff 0xfe }, in one uncompressed gRPC frame.
    let message = [0x0a, 0x02, 0xff, 0xfe];
    let mut frame = vec![0u8];
    frame.extend_from_slice(&(message.len() as u32).to_be_bytes());
    frame.extend_from_slice(&message);
    let r = h2
        .post(s.http("/colabsfm.v1.MapService/GetMap"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .bearer_auth(&k)
        .body(frame)
        .send()
        .await
        .expect("GetMap");
    let status = r
        .headers()
        .get("grpc-status")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    assert_eq!(status.as_deref(), Some("3"), "{:?}", r.headers());
}

/// Uploads in progress are bounded (`limits.max_concurrent_uploads`): one stalled mid-body
/// holds the only slot, so another upload gets 429 with Retry-After (REST) /
/// RESOURCE_EXHAUSTED (gRPC) naming the limit, and is accepted once the slot is free.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_uploads_are_bounded() {
    use std::io::Write;
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(
        dir.path(),
        &["limits.max_concurrent_uploads=1", "merge.auto=false"],
    );
    let body = ply(&map(1, pose(0)));
    let mut stalled = std::net::TcpStream::connect(&s.addr).expect("connect");
    stalled
        .write_all(
            format!(
                "POST /maps?format=ply HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {k}\r\n\
                 Content-Length: {}\r\n\r\n",
                body.len()
            )
            .as_bytes(),
        )
        .expect("write");
    stalled.write_all(&body[..body.len() / 2]).expect("write");
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;

    let c = http();
    let r = upload_rest(&c, &s, &k, "name=b", body.clone()).await;
    assert_eq!(r.status(), 429);
    assert!(r.headers().get("retry-after").is_some());
    let msg = error_message(r).await;
    assert!(msg.contains("limits.max_concurrent_uploads = 1"), "{msg}");
    let mut g = s.grpc().await;
    let st = upload_grpc(&mut g, &k, "c", &map(2, pose(1)), false)
        .await
        .expect_err("no slot");
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);
    // Inline registration clouds are uploads too: a multipart register and a gRPC Register
    // with a cloud need the slot (two stored map ids do not).
    let small = map(3, pose(0)).select(&(0..300).collect::<Vec<_>>());
    let form = reqwest::multipart::Form::new()
        .part(
            "source",
            reqwest::multipart::Part::bytes(ply(&small)).file_name("s.ply"),
        )
        .part(
            "target",
            reqwest::multipart::Part::bytes(ply(&small)).file_name("t.ply"),
        );
    let r = c
        .post(s.http("/register?async=true"))
        .bearer_auth(&k)
        .multipart(form)
        .send()
        .await
        .expect("answered");
    assert_eq!(r.status(), 429);
    assert!(error_message(r)
        .await
        .contains("limits.max_concurrent_uploads"));
    let packed = convert::packed_from_cloud(&small);
    let st = g
        .register(authed(
            pb::RegisterRequest {
                source: Some(pb::register_request::Source::SourceCloud(packed.clone())),
                target: Some(pb::register_request::Target::TargetCloud(packed)),
                r#async: true,
                ..Default::default()
            },
            &k,
        ))
        .await
        .expect_err("no slot");
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);

    // The stalled upload finishes: the slot is free again.
    stalled.write_all(&body[body.len() / 2..]).expect("write");
    let mut answer = [0u8; 12];
    std::io::Read::read_exact(&mut stalled, &mut answer).expect("answer");
    assert_eq!(&answer[9..12], b"201");
    let r = upload_rest(&c, &s, &k, "name=b", body).await;
    assert_eq!(r.status(), 201);
}

/// A refusal answered before the body is read (bad query string, bad key, bad `geo`) still
/// reaches a client that writes its whole body first. The body is far larger than the
/// loopback socket buffers, so without the server reading the rest the client would get a
/// broken pipe every time, not the 4xx.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn early_refusals_reach_a_client_still_sending() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(
        dir.path(),
        &["limits.max_upload_bytes=100000000", "merge.auto=false"],
    );
    let c = http();
    let body = vec![b'x'; 64 << 20];
    for (query, key, status, says) in [
        ("name=a&geo=47,181,0,2", k.as_str(), 400, "longitude"),
        ("name=a&labels=site", k.as_str(), 400, "key=value"),
        ("name=a", "not-a-key", 401, ""),
    ] {
        let r = upload_rest(&c, &s, key, query, body.clone()).await;
        assert_eq!(r.status(), status, "{query}");
        let msg = error_message(r).await;
        assert!(msg.contains(says), "{query}: {msg}");
    }
    assert!(map_ids(&c, &s, &k).await.is_empty());
}

/// A binary little-endian PLY of `points` with `property double` coordinates.
fn double_ply(points: &[[f64; 3]]) -> Vec<u8> {
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty double x\n\
         property double y\nproperty double z\nend_header\n",
        points.len()
    )
    .into_bytes();
    for p in points {
        for c in p {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    out
}

/// An upload whose body is too slow gets its 408 at `limits.request_timeout_s` and the
/// connection is closed: the rest of the body is not waited for again (that took twice the
/// timeout).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_upload_gets_its_408_once_and_is_closed() {
    use std::io::{Read, Write};
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(
        dir.path(),
        &["limits.request_timeout_s=2", "merge.auto=false"],
    );
    let mut slow = std::net::TcpStream::connect(&s.addr).expect("connect");
    slow.set_read_timeout(Some(std::time::Duration::from_secs(10)))
        .expect("timeout");
    let started = std::time::Instant::now();
    slow.write_all(
        format!(
            "POST /maps?format=ply HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {k}\r\n\
             Content-Length: 100000\r\n\r\nply\n"
        )
        .as_bytes(),
    )
    .expect("write");
    let mut answer = Vec::new();
    let _ = slow.read_to_end(&mut answer);
    let waited = started.elapsed().as_secs_f64();
    let text = String::from_utf8_lossy(&answer);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(
        text.to_ascii_lowercase().contains("connection: close"),
        "{text}"
    );
    assert!(
        waited < 3.5,
        "answered after {waited:.1} s with limits.request_timeout_s = 2"
    );
}

/// A body that stalls is cut at `limits.min_body_bytes_per_s` once `limits.min_body_grace_s`
/// have passed, long before `limits.request_timeout_s`: a raw upload and a multipart one each
/// get a 408 naming the key and a closed connection, and the only upload slot is free again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_body_is_cut_at_the_minimum_rate() {
    use std::io::{Read, Write};
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(
        dir.path(),
        &[
            "limits.request_timeout_s=120",
            "limits.min_body_bytes_per_s=1000",
            "limits.min_body_grace_s=1",
            "limits.max_concurrent_uploads=1",
            "merge.auto=false",
        ],
    );
    let heads = [
        "POST /maps?format=ply HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n".to_string(),
        "POST /maps HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n\
         Content-Type: multipart/form-data; boundary=XX\r\n"
            .to_string(),
    ];
    let starts = [
        "ply\n",
        "--XX\r\nContent-Disposition: form-data; name=\"file\"; filename=\"m.ply\"\r\n\r\nply\n",
    ];
    for (head, start) in heads.iter().zip(starts) {
        let mut slow = std::net::TcpStream::connect(&s.addr).expect("connect");
        slow.set_read_timeout(Some(std::time::Duration::from_secs(20)))
            .expect("timeout");
        let started = std::time::Instant::now();
        slow.write_all(format!("{head}Authorization: Bearer {k}\r\n\r\n{start}").as_bytes())
            .expect("write");
        let mut answer = Vec::new();
        let _ = slow.read_to_end(&mut answer);
        let waited = started.elapsed().as_secs_f64();
        let text = String::from_utf8_lossy(&answer);
        assert!(text.starts_with("HTTP/1.1 408"), "{text}");
        assert!(
            text.contains("limits.min_body_bytes_per_s = 1000"),
            "{text}"
        );
        assert!(
            text.to_ascii_lowercase().contains("connection: close"),
            "{text}"
        );
        assert!(
            (0.9..5.0).contains(&waited),
            "answered after {waited:.1} s with a 1 s grace"
        );
    }
    let r = upload_rest(&http(), &s, &k, "name=b", ply(&map(1, pose(0)))).await;
    assert_eq!(r.status(), 201);
}

/// Upload slots are shared fairly: a tenant holds at most
/// `limits.max_concurrent_uploads_per_tenant` of them, so two of its uploads stalled mid-body
/// refuse its third (429 naming the key) while another tenant still uploads.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_tenant_cannot_take_every_upload_slot() {
    use std::io::Write;
    let dir = tempfile::tempdir().expect("tempdir");
    let a = key(dir.path(), "acme", false);
    let b = key(dir.path(), "globex", false);
    let s = Server::start(
        dir.path(),
        &[
            "limits.max_concurrent_uploads=3",
            "limits.max_concurrent_uploads_per_tenant=2",
            "merge.auto=false",
        ],
    );
    let body = ply(&map(1, pose(0)));
    let mut stalled = Vec::new();
    for _ in 0..2 {
        let mut t = std::net::TcpStream::connect(&s.addr).expect("connect");
        t.write_all(
            format!(
                "POST /maps?format=ply HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {a}\r\n\
                 Content-Length: {}\r\n\r\n",
                body.len()
            )
            .as_bytes(),
        )
        .expect("write");
        t.write_all(&body[..100]).expect("write");
        stalled.push(t);
    }
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let c = http();
    let r = upload_rest(&c, &s, &a, "name=third", body.clone()).await;
    assert_eq!(r.status(), 429);
    let msg = error_message(r).await;
    assert!(
        msg.contains("limits.max_concurrent_uploads_per_tenant = 2"),
        "{msg}"
    );
    let r = upload_rest(&c, &s, &b, "name=theirs", body).await;
    assert_eq!(r.status(), 201, "another tenant still uploads");
    drop(stalled);
}

/// A method a path does not take is 405 in the problem-details shape, naming the method and
/// the path (it used to be an empty body).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_method_is_a_problem_405() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &["merge.auto=false"]);
    let c = http();
    for (method, path) in [
        (reqwest::Method::DELETE, "/v1/maps"),
        (reqwest::Method::PUT, "/maps/m1"),
        (reqwest::Method::GET, "/register"),
    ] {
        let r = c
            .request(method.clone(), s.http(path))
            .bearer_auth(&k)
            .send()
            .await
            .expect("answered");
        assert_eq!(r.status(), 405, "{method} {path}");
        let ct = r
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        assert_eq!(ct, "application/problem+json", "{method} {path}");
        let e = json(r).await;
        assert_eq!(e["status"], 405, "{e}");
        assert_eq!(e["code"], "method_not_allowed", "{e}");
        assert!(
            e["detail"]
                .as_str()
                .is_some_and(|d| d.contains(method.as_str())),
            "{e}"
        );
    }
}

/// A request head past its bounds is answered in the problem shape with true numbers
/// (hyper's own answers were empty 414 / 431 bodies), before any route; so is plain gRPC over
/// HTTP/1.1.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_heads_and_grpc_over_http1_are_problems() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(
        dir.path(),
        &[
            "merge.auto=false",
            "limits.max_uri_bytes=1000",
            "limits.max_headers=20",
        ],
    );
    let c = http();
    let problem = |r: reqwest::Response, status: u16| async move {
        assert_eq!(r.status(), status);
        let ct = r
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        assert_eq!(ct, "application/problem+json");
        json(r).await
    };
    let long = format!("/v1/maps?name={}", "a".repeat(1200));
    let r = c
        .get(s.http(&long))
        .bearer_auth(&k)
        .send()
        .await
        .expect("answered");
    let e = problem(r, 414).await;
    assert_eq!(e["code"], "uri_too_long", "{e}");
    let d = e["detail"].as_str().unwrap_or("");
    let target = format!("{} bytes", long.len());
    assert!(
        d.contains("limits.max_uri_bytes = 1000") && d.contains(&target),
        "{e}"
    );

    let mut many = c.get(s.http("/v1/maps")).bearer_auth(&k);
    for i in 0..30 {
        many = many.header(format!("x-extra-{i}"), "1");
    }
    let e = problem(many.send().await.expect("answered"), 431).await;
    assert_eq!(e["code"], "headers_too_large", "{e}");
    assert!(
        e["detail"]
            .as_str()
            .unwrap_or("")
            .contains("limits.max_headers = 20"),
        "{e}"
    );
    // A head that fits still reaches the routes.
    let r = c
        .get(s.http("/v1/maps"))
        .bearer_auth(&k)
        .send()
        .await
        .expect("answered");
    assert_eq!(r.status(), 200);

    let r = http()
        .post(s.http("/colabsfm.v1.MapService/ListMaps"))
        .header("content-type", "application/grpc")
        .body(vec![0u8, 0, 0, 0, 0])
        .send()
        .await
        .expect("answered");
    let e = problem(r, 400).await;
    assert_eq!(e["code"], "grpc_needs_http2", "{e}");
}
