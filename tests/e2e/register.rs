//! Registration methods: "auto", "fpfh", "network" and "hybrid", with and without the bundled model.

use colabsfm_proto::v1 as pb;

use crate::harness::{
    assert_close, authed, error_message, http, json, key, map, ply, pose, sim3_of, upload_rest,
    Server,
};

/// The learned matcher. With the bundled model "auto" (the default) runs the model manifest's
/// `default_method`; an explicit "network" runs it, reported as method "network" with the
/// model's name in model_version; "hybrid" runs both and names the kept one ("hybrid:fpfh" or
/// "hybrid:network"); "fpfh" stays selectable. With `network.model=none` "auto" is fpfh and an
/// explicit "network" or "hybrid" is refused with 400 / INVALID_ARGUMENT saying why.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn network_method_selection() {
    let bundled = colabsfm_server::network::bundled_manifest().expect("bundled manifest");
    let c = http();
    for (sets, network) in [
        (&["jobs.workers=1"][..], true),
        (&["network.model=none"][..], false),
    ] {
        let dir = tempfile::tempdir().expect("tempdir");
        let k = key(dir.path(), "acme", false);
        let s = Server::start(dir.path(), sets);
        let mut g = s.grpc().await;
        let a =
            json(upload_rest(&c, &s, &k, "name=a&auto_merge=false", ply(&map(1, pose(0)))).await)
                .await;
        let b =
            json(upload_rest(&c, &s, &k, "name=b&auto_merge=false", ply(&map(2, pose(1)))).await)
                .await;
        let (a_id, b_id) = (a["id"].as_str().expect("a"), b["id"].as_str().expect("b"));
        let register = |method: Option<&str>| {
            let mut body = serde_json::json!({"source_map_id": b_id, "target_map_id": a_id});
            if let Some(m) = method {
                body["method"] = m.into();
            }
            c.post(s.http("/register"))
                .bearer_auth(&k)
                .json(&body)
                .send()
        };
        let reg = json(register(None).await.expect("register")).await;
        assert_eq!(reg["job"]["state"], "done", "{reg}");
        let auto = if network {
            bundled.default_method.as_str()
        } else {
            "fpfh"
        };
        let method = reg["registration"]["method"].as_str().unwrap_or("");
        assert!(
            method == auto || (auto == "hybrid" && method.starts_with("hybrid:")),
            "auto is {auto}: {reg}"
        );
        let reg = json(register(Some("fpfh")).await.expect("register")).await;
        assert_eq!(reg["registration"]["method"], "fpfh", "{reg}");
        assert_eq!(
            reg["registration"]["candidates"],
            serde_json::json!([]),
            "{reg}"
        );
        assert!(
            !reg["registration"]["model_version"]
                .as_str()
                .unwrap_or("/")
                .contains('/'),
            "{reg}"
        );
        assert_close(
            &sim3_of(&reg["registration"]["target_from_source"]),
            &pose(1).inverse(),
            "fpfh a_from_b",
        );
        let r = register(Some("network")).await.expect("register");
        if network {
            assert_eq!(r.status(), 200);
            let reg = json(r).await;
            assert_eq!(reg["job"]["state"], "done", "{reg}");
            assert_eq!(reg["registration"]["method"], "network", "{reg}");
            let mv = reg["registration"]["model_version"].as_str().unwrap_or("");
            assert!(mv.ends_with(&format!("/{}", bundled.name)), "{reg}");
            // hybrid: both matchers run, the kept one is named, the model is recorded.
            let r = register(Some("hybrid")).await.expect("register");
            assert_eq!(r.status(), 200);
            let reg = json(r).await;
            assert_eq!(reg["job"]["state"], "done", "{reg}");
            let kept = reg["registration"]["method"].as_str().unwrap_or("");
            assert!(kept == "hybrid:fpfh" || kept == "hybrid:network", "{reg}");
            // Both matchers' outcomes are reported; the kept one is named and scored highest.
            let cands = reg["registration"]["candidates"]
                .as_array()
                .expect("candidates");
            let mut methods: Vec<&str> =
                cands.iter().filter_map(|c| c["method"].as_str()).collect();
            methods.sort_unstable();
            assert_eq!(methods, ["fpfh", "network"], "{reg}");
            let winner: Vec<_> = cands.iter().filter(|c| c["kept"] == true).collect();
            assert_eq!(winner.len(), 1, "{reg}");
            assert_eq!(
                format!("hybrid:{}", winner[0]["method"].as_str().unwrap_or("")),
                kept
            );
            let score = |c: &serde_json::Value| c["score"].as_f64().unwrap_or(-1.0);
            assert!(cands.iter().all(|c| score(c) <= score(winner[0])), "{reg}");
            assert!(score(winner[0]) > 0.5, "maps overlap fully: {reg}");
            // The same over gRPC, read back from the store.
            let id = reg["registration"]["id"].as_str().expect("id").to_string();
            let got = g
                .get_registration(authed(pb::GetRegistrationRequest { id }, &k))
                .await
                .expect("get_registration")
                .into_inner();
            assert_eq!(got.candidates.len(), 2, "{got:?}");
            assert_eq!(
                got.candidates.iter().filter(|c| c.kept).count(),
                1,
                "{got:?}"
            );
            let mv = reg["registration"]["model_version"].as_str().unwrap_or("");
            assert!(mv.ends_with(&format!("/{}", bundled.name)), "{reg}");
            assert_close(
                &sim3_of(&reg["registration"]["target_from_source"]),
                &pose(1).inverse(),
                "hybrid a_from_b",
            );
        } else {
            assert_eq!(r.status(), 400);
            let msg = error_message(r).await;
            assert!(msg.contains("\"network\" is not available"), "{msg}");
            let r = register(Some("hybrid")).await.expect("register");
            assert_eq!(r.status(), 400);
            let msg = error_message(r).await;
            assert!(msg.contains("\"hybrid\" is not available"), "{msg}");
            let e = g
                .register(authed(
                    pb::RegisterRequest {
                        source: Some(pb::register_request::Source::SourceMapId(b_id.into())),
                        target: Some(pb::register_request::Target::TargetMapId(a_id.into())),
                        method: "network".into(),
                        ..Default::default()
                    },
                    &k,
                ))
                .await
                .expect_err("network is unavailable");
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
        }
    }
}
