//! Device frames (gravity and metric scale): hinted uploads over REST (PLY, COLMAP) and gRPC
//! merge by a yaw-only registration whose poses match the truth; the hint is stored, returned,
//! editable and exported; every bad hint and every unknown query parameter is refused with
//! the field named and nothing stored.

use colabsfm_proto::v1 as pb;
use model::Sim3;
use nalgebra::{Rotation3, Vector3};
use prost::Message;
use tonic::transport::Channel;

use crate::harness::{
    authed, error_message, graph, http, json, key, map, map_ids, merge_jobs, sim3_of, upload_grpc,
    upload_rest, wait_job, Server,
};

/// The scene's up (the synthetic scenes stand on z = 0).
fn world_up() -> Vector3<f64> {
    Vector3::z()
}

/// An XR-like `map_from_world`: +y up (the scene's +z turned onto +y), a yaw, a shift and a
/// scale near 1 (metric, 1 % apart).
fn xr_pose(yaw_deg: f64, shift: [f64; 3], scale: f64) -> Sim3 {
    let y_from_z = Rotation3::from_axis_angle(&Vector3::x_axis(), -std::f64::consts::FRAC_PI_2);
    let yaw = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians());
    Sim3::new(scale, y_from_z * yaw, Vector3::from(shift))
}

/// The hint of a map with `map_from_world`, `tilt_deg` off about x.
fn hinted_up(map_from_world: &Sim3, tilt_deg: f64) -> Vector3<f64> {
    Rotation3::from_axis_angle(&Vector3::x_axis(), tilt_deg.to_radians())
        * (map_from_world.rotation * world_up())
}

fn frame_pb(up: Vector3<f64>, metric: bool) -> pb::DeviceFrame {
    pb::DeviceFrame {
        up: Some(pb::Vec3 {
            x: up.x,
            y: up.y,
            z: up.z,
        }),
        metric,
        up_accuracy_deg: 0.0,
        scale_accuracy: 0.0,
    }
}

/// A packed upload over gRPC with a device frame.
async fn upload_hinted_grpc(
    g: &mut pb::map_service_client::MapServiceClient<Channel>,
    k: &str,
    name: &str,
    cloud: &model::PointCloud,
    frame: Option<pb::DeviceFrame>,
) -> Result<pb::Map, tonic::Status> {
    let bytes = colabsfm_server::convert::packed_from_cloud(cloud).encode_to_vec();
    let msgs = vec![
        pb::UploadMapRequest {
            msg: Some(pb::upload_map_request::Msg::Header(pb::UploadHeader {
                name: name.into(),
                format: pb::MapFormat::Packed as i32,
                options: Some(pb::UploadOptions {
                    auto_merge: Some(true),
                }),
                device_frame: frame,
                ..Default::default()
            })),
        },
        pb::UploadMapRequest {
            msg: Some(pb::upload_map_request::Msg::Chunk(bytes)),
        },
    ];
    g.upload_map(authed(tokio_stream::iter(msgs), k))
        .await
        .map(|r| r.into_inner())
}

fn query_up(up: &Vector3<f64>) -> String {
    format!("up={},{},{}", up.x, up.y, up.z)
}

/// Three maps of one scene in XR frames (hints 0.7° off, scales 1 % apart): a PLY over REST, a
/// COLMAP model over REST and a packed cloud over gRPC, all with hints. Their merge jobs run
/// gravity-aligned (a "level" stage), and the graph's poses match the truth. The hint is in
/// `Map`, editable by PATCH / UpdateMap, and a merged PLY names its component's up.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hinted_maps_merge_by_a_yaw_and_keep_their_frames() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &[]);
    let c = http();
    let mut g = s.grpc().await;
    let poses = [
        xr_pose(0.0, [0.0, 0.0, 0.0], 1.0),
        xr_pose(130.0, [3.0, -1.0, 2.0], 1.01),
        xr_pose(-75.0, [-2.0, 0.5, 4.0], 0.99),
    ];
    // A: PLY over REST.
    let a_up = hinted_up(&poses[0], 0.7);
    let r = upload_rest(
        &c,
        &s,
        &k,
        &format!("name=a&{}&metric=true", query_up(&a_up)),
        crate::harness::ply(&map(1, poses[0])),
    )
    .await;
    assert_eq!(r.status(), 201);
    let a = json(r).await;
    let f = &a["device_frame"];
    assert_eq!(f["metric"], true, "{a}");
    assert_eq!(f["up_accuracy_deg"], 2.0, "the default");
    let up_norm = ["x", "y", "z"]
        .iter()
        .map(|k| f["up"][k].as_f64().unwrap_or(0.0).powi(2))
        .sum::<f64>();
    assert!((up_norm - 1.0).abs() < 1e-9, "normalised: {f}");
    // B: COLMAP over REST, the same scene moved by B's pose.
    let rec = model::dataset::synth::generate(&model::dataset::synth::SynthOptions::small(), 7);
    let moved = model::dataset::partial::transform_reconstruction(&rec, &poses[1]);
    let bin = model::sfm::formats::colmap::to_binary_bytes(&moved).expect("bytes");
    let tar = colabsfm_server::ingest::tar_files(&[
        ("cameras.bin", &bin.cameras),
        ("images.bin", &bin.images),
        ("points3D.bin", &bin.points3d),
    ])
    .expect("tar");
    let b_up = hinted_up(&poses[1], -0.7);
    let r = upload_rest(
        &c,
        &s,
        &k,
        &format!("name=b&format=colmap&{}&metric=true", query_up(&b_up)),
        tar,
    )
    .await;
    assert_eq!(r.status(), 201);
    let b = json(r).await;
    // C: packed over gRPC.
    let c_up = hinted_up(&poses[2], 0.5);
    let cm = upload_hinted_grpc(
        &mut g,
        &k,
        "c",
        &map(3, poses[2]),
        Some(frame_pb(c_up, true)),
    )
    .await
    .expect("upload");
    assert!(cm.device_frame.as_ref().is_some_and(|f| f.metric));
    let mut jobs = merge_jobs(&b);
    jobs.extend(cm.merge_job_ids.iter().cloned());
    assert_eq!(jobs.len(), 3);
    for job in &jobs {
        let done = wait_job(&c, &s, &k, job).await;
        assert_eq!(done["state"], "done", "{done}");
        let reg_id = done["registration_id"].as_str().unwrap_or("");
        let reg = json(
            c.get(s.http(&format!("/registrations/{reg_id}")))
                .bearer_auth(&k)
                .send()
                .await
                .expect("registration"),
        )
        .await;
        let stages: Vec<&str> = reg["timings"]
            .as_array()
            .map(|t| t.iter().filter_map(|x| x["stage"].as_str()).collect())
            .unwrap_or_default();
        assert!(stages.contains(&"level"), "gravity-aligned: {stages:?}");
    }
    let gr = graph(&c, &s, &k).await;
    assert_eq!(gr["components"].as_array().map(Vec::len), Some(1), "{gr}");
    let ids = [
        a["id"].as_str().expect("id"),
        b["id"].as_str().expect("id"),
        cm.id.as_str(),
    ];
    let pose_of = |id: &str| -> Sim3 {
        let n = gr["nodes"]
            .as_array()
            .and_then(|ns| ns.iter().find(|n| n["map_id"] == id))
            .expect("node");
        sim3_of(&n["component_from_map"])
    };
    // The component's frame is a's (the oldest): component_from_m = a_from_world · world_from_m.
    for (i, id) in ids.iter().enumerate() {
        let truth = poses[0] * poses[i].inverse();
        let est = pose_of(id);
        let err = (est.rotation.inverse() * truth.rotation)
            .angle()
            .to_degrees();
        assert!(err < 2.0, "map {i}: {err}°");
        assert!(
            (est.scale / truth.scale - 1.0).abs() < 0.05,
            "map {i}: scale"
        );
    }

    // The merged PLY says which axis is up (a's hint, the component's frame).
    let comp = gr["components"][0]["id"].as_str().expect("component id");
    let ply = c
        .get(s.http(&format!("/graph/components/{comp}/merged.ply")))
        .bearer_auth(&k)
        .send()
        .await
        .expect("merged")
        .bytes()
        .await
        .expect("bytes");
    let header = String::from_utf8_lossy(&ply[..ply.len().min(4096)]).to_string();
    assert!(header.contains("comment up "), "{header}");

    // PATCH: clear, then set again.
    let a_id = ids[0];
    let r = c
        .patch(s.http(&format!("/maps/{a_id}")))
        .bearer_auth(&k)
        .json(&serde_json::json!({"device_frame": null}))
        .send()
        .await
        .expect("patch");
    assert_eq!(r.status(), 200);
    assert!(json(r)
        .await
        .get("device_frame")
        .is_none_or(|f| f.is_null()));
    let r = c
        .patch(s.http(&format!("/maps/{a_id}")))
        .bearer_auth(&k)
        .json(&serde_json::json!({"device_frame": {"up": [0.0, 2.0, 0.0], "metric": false}}))
        .send()
        .await
        .expect("patch");
    assert_eq!(r.status(), 200);
    let m = json(r).await;
    assert_eq!(m["device_frame"]["up"]["y"], 1.0, "{m}");
    assert_eq!(m["device_frame"]["metric"], false, "{m}");
    let r = c
        .patch(s.http(&format!("/maps/{a_id}")))
        .bearer_auth(&k)
        .json(&serde_json::json!({"device_frame": {"up": [0.0, 0.0, 0.0]}}))
        .send()
        .await
        .expect("patch");
    assert_eq!(r.status(), 400);
    assert!(error_message(r).await.contains("up"));
    // Over gRPC: set and clear together is refused; clear alone works.
    let st = g
        .update_map(authed(
            pb::UpdateMapRequest {
                id: cm.id.clone(),
                device_frame: Some(frame_pb(Vector3::y(), true)),
                clear_device_frame: true,
                ..Default::default()
            },
            &k,
        ))
        .await
        .expect_err("both");
    assert_eq!(st.code(), tonic::Code::InvalidArgument);
    let cleared = g
        .update_map(authed(
            pb::UpdateMapRequest {
                id: cm.id.clone(),
                clear_device_frame: true,
                ..Default::default()
            },
            &k,
        ))
        .await
        .expect("clear")
        .into_inner();
    assert!(cleared.device_frame.is_none());
}

/// Every bad hint is refused, naming its field, and nothing is stored; so is every unknown
/// query parameter, on routes with parameters and on routes without.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_hints_and_unknown_parameters_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = key(dir.path(), "acme", false);
    let s = Server::start(dir.path(), &["merge.auto=false"]);
    let c = http();
    let mut g = s.grpc().await;
    let small = map(1, Sim3::identity()).select(&(0..300).collect::<Vec<_>>());
    let body = crate::harness::ply(&small);
    for (query, names) in [
        ("up=0,0,0", "up"),
        ("up=1,2", "up"),
        ("up=1,2,3,4", "up"),
        ("up=nan,0,1", "up"),
        ("up=inf,0,1", "up"),
        ("up=a,b,c", "up"),
        ("up=0,1,0&metric=maybe", "metric"),
        ("metric=true", "up"),
        ("up=0,1,0&up_accuracy_deg=-1", "up_accuracy_deg"),
        ("up=0,1,0&up_accuracy_deg=90", "up_accuracy_deg"),
        ("up=0,1,0&scale_accuracy=2", "scale_accuracy"),
        ("up=0,1,0&scale_accuracy=x", "scale_accuracy"),
        ("nosuch=1", "nosuch"),
        ("auto_marge=false", "auto_marge"),
    ] {
        let r = upload_rest(&c, &s, &k, query, body.clone()).await;
        assert_eq!(r.status(), 400, "{query}");
        let m = error_message(r).await;
        assert!(m.contains(names), "{query}: {m}");
    }
    for frame in [
        pb::DeviceFrame::default(),
        frame_pb(Vector3::zeros(), true),
        frame_pb(Vector3::new(f64::NAN, 1.0, 0.0), true),
        pb::DeviceFrame {
            up_accuracy_deg: -3.0,
            ..frame_pb(Vector3::y(), true)
        },
    ] {
        let st = upload_hinted_grpc(&mut g, &k, "bad", &small, Some(frame))
            .await
            .expect_err("refused");
        assert_eq!(st.code(), tonic::Code::InvalidArgument, "{frame:?}");
        assert!(st.message().contains("device_frame"), "{}", st.message());
    }
    assert!(map_ids(&c, &s, &k).await.is_empty(), "nothing stored");
    let m = upload_grpc(&mut g, &k, "ok", &small, false)
        .await
        .expect("upload");
    for path in [
        format!("/maps/{}?x=1", m.id),
        format!("/maps/{}/points.ply?frame=map", m.id),
        "/maps?page_sise=3".to_string(),
        "/graph?tenants=acme".to_string(),
        "/jobs?stat=queued".to_string(),
    ] {
        let r = c
            .get(s.http(&path))
            .bearer_auth(&k)
            .send()
            .await
            .expect("answered");
        assert_eq!(r.status(), 400, "{path}");
        let e = error_message(r).await;
        assert!(
            e.contains("unknown") || e.contains("parameter"),
            "{path}: {e}"
        );
    }
    let r = c
        .post(s.http("/register?asink=true"))
        .bearer_auth(&k)
        .json(&serde_json::json!({"source_map_id": m.id, "target_map_id": m.id}))
        .send()
        .await
        .expect("answered");
    assert_eq!(r.status(), 400);
    assert!(error_message(r).await.contains("asink"));
}
