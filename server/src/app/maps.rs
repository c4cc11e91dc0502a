//! Maps: upload (parse, validate, store, then queue automatic merging), read, list, delete and
//! export as PLY.

use std::sync::atomic::Ordering;

use colabsfm_proto::v1 as pb;
use model::merge::descriptor::GlobalDescriptor;
use model::merge::policy;
use model::registration::gravity::DeviceFrame;
use model::PointCloud;

use super::{paging, require_write, AppState, ChangeKind, RegisterJob};
use crate::convert;
use crate::error::ApiError;
use crate::ingest::{self, UploadData};
use crate::store::{
    Enqueued, Inserted, JobKind, MapMeta, NewMap, Object, Origin, Principal, QuotaBound, UploadKey,
};

/// An upload, as received by a front end.
#[derive(Debug)]
pub struct UploadInput {
    pub name: String,
    pub data: UploadData,
    pub auto_merge: Option<bool>,
    /// The client's `Idempotency-Key` (header or gRPC metadata): a retry with the same key and
    /// the same bytes returns the map the first upload stored.
    pub idempotency_key: Option<String>,
    /// The map's labels ([`check_labels`]).
    pub labels: Labels,
    /// Where the device was ([`check_geo`]), if it said.
    pub geo: Option<pb::GeoHint>,
    /// What the device knows of the map's frame ([`check_device_frame`]), if it said.
    pub device_frame: Option<pb::DeviceFrame>,
}

/// Checks a device frame, naming the field that is wrong: `up` present, three finite numbers
/// not all zero (normalised here); accuracies 0 (the defaults) or within their bounds.
pub fn check_device_frame(f: &pb::DeviceFrame) -> Result<DeviceFrame, ApiError> {
    let up = f.up.as_ref().ok_or_else(|| {
        ApiError::InvalidArgument(
            "device_frame.up is missing: the up direction is what a device frame says".into(),
        )
    })?;
    DeviceFrame::new(
        [up.x, up.y, up.z],
        f.metric,
        f.up_accuracy_deg,
        f.scale_accuracy,
    )
    .map_err(|e| ApiError::InvalidArgument(format!("device_frame: {e}")))
}

/// The device frame of URL values (query or form fields): `up=x,y,z` (three numbers),
/// `metric=true|false`, `up_accuracy_deg`, `scale_accuracy` (numbers); none of them: none.
/// `metric` and the accuracies need `up`.
pub fn parse_device_frame(
    up: Option<&str>,
    metric: Option<&str>,
    up_accuracy_deg: Option<&str>,
    scale_accuracy: Option<&str>,
) -> Result<Option<pb::DeviceFrame>, ApiError> {
    let metric = parse_bool(metric, "metric")?;
    let number = |v: Option<&str>, name: &str| -> Result<f64, ApiError> {
        v.map_or(Ok(0.0), |t| {
            t.trim().parse::<f64>().map_err(|_| {
                ApiError::InvalidArgument(format!(
                    "{name}={:?}: expected a number",
                    t.chars().take(64).collect::<String>()
                ))
            })
        })
    };
    let up_accuracy_deg = number(up_accuracy_deg, "up_accuracy_deg")?;
    let scale_accuracy = number(scale_accuracy, "scale_accuracy")?;
    let Some(text) = up.filter(|t| !t.is_empty()) else {
        if metric.is_some() || up_accuracy_deg != 0.0 || scale_accuracy != 0.0 {
            return Err(ApiError::InvalidArgument(
                "metric, up_accuracy_deg and scale_accuracy describe a device frame: give its \
                 up direction too (up=x,y,z)"
                    .into(),
            ));
        }
        return Ok(None);
    };
    let v = comma_numbers("up", text, "three numbers x,y,z")?;
    let [x, y, z] = v[..] else {
        return Err(ApiError::InvalidArgument(format!(
            "up: {} numbers, expected three (x,y,z)",
            v.len()
        )));
    };
    let frame = pb::DeviceFrame {
        up: Some(pb::Vec3 { x, y, z }),
        metric: metric.unwrap_or(false),
        up_accuracy_deg,
        scale_accuracy,
    };
    check_device_frame(&frame)?;
    Ok(Some(frame))
}

/// A boolean URL value (`1`, `true`, `yes`, `on` / `0`, `false`, `no`, `off`); absent or empty:
/// `None`; anything else is a 400 naming `what`.
pub fn parse_bool(v: Option<&str>, what: &str) -> Result<Option<bool>, ApiError> {
    match v {
        None | Some("") => Ok(None),
        Some("1" | "true" | "yes" | "on") => Ok(Some(true)),
        Some("0" | "false" | "no" | "off") => Ok(Some(false)),
        Some(other) => Err(ApiError::InvalidArgument(format!(
            "{what}={other:?} is not a boolean"
        ))),
    }
}

/// Checks a geo hint: WGS84 latitude within ±90°, longitude within ±180°, a finite height and a
/// positive finite accuracy of at most 100 km.
pub fn check_geo(g: &pb::GeoHint) -> Result<model::geometry::geo::GeoPoint, ApiError> {
    let p = model::geometry::geo::GeoPoint {
        latitude_deg: g.latitude_deg,
        longitude_deg: g.longitude_deg,
        height_m: g.height_m,
    };
    if !p.is_valid() {
        return Err(ApiError::InvalidArgument(format!(
            "geo: latitude {} must be within ±90°, longitude {} within ±180°, height {} finite",
            g.latitude_deg, g.longitude_deg, g.height_m
        )));
    }
    if !(g.accuracy_m.is_finite() && g.accuracy_m > 0.0 && g.accuracy_m <= 100_000.0) {
        return Err(ApiError::InvalidArgument(format!(
            "geo: accuracy {} m must be positive and at most 100000",
            g.accuracy_m
        )));
    }
    Ok(p)
}

/// The comma-separated numbers of the URL value `name=text`; a 400 naming `name` and what was
/// `expected` when one is not a number.
fn comma_numbers(name: &str, text: &str, expected: &str) -> Result<Vec<f64>, ApiError> {
    text.split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            ApiError::InvalidArgument(format!(
                "{name}={:?}: expected {expected}",
                text.chars().take(64).collect::<String>()
            ))
        })
}

/// `lat,lon,height,accuracy` (a URL query value) as a geo hint; empty: none.
pub fn parse_geo(text: &str) -> Result<Option<pb::GeoHint>, ApiError> {
    if text.is_empty() {
        return Ok(None);
    }
    let v = comma_numbers("geo", text, "latitude,longitude,height_m,accuracy_m")?;
    let [latitude_deg, longitude_deg, height_m, accuracy_m] = v[..] else {
        return Err(ApiError::InvalidArgument(format!(
            "geo: {} numbers, expected latitude,longitude,height_m,accuracy_m",
            v.len()
        )));
    };
    Ok(Some(pb::GeoHint {
        latitude_deg,
        longitude_deg,
        height_m,
        accuracy_m,
    }))
}

/// The centroid of a map's camera centres (its points' centroid when no camera is known):
/// where its geo hint is.
/// An upload's checked metadata ([`AppState::upload_meta`]).
struct UploadMeta {
    name: String,
    labels: String,
    geo_point: Option<model::geometry::geo::GeoPoint>,
    device_frame: Option<String>,
    auto_merge: bool,
}

/// The stored geo hint (JSON) of an upload whose client gave `hint` at `position`, anchored at
/// the cloud's [`geo_anchor`]; `None` without one.
fn geo_hint_json(
    position: Option<model::geometry::geo::GeoPoint>,
    hint: Option<&pb::GeoHint>,
    cloud: &PointCloud,
) -> Result<Option<String>, ApiError> {
    let (Some(position), Some(g)) = (position, hint) else {
        return Ok(None);
    };
    serde_json::to_string(&model::merge::georef::GeoHint {
        position,
        accuracy_m: g.accuracy_m,
        anchor: geo_anchor(cloud),
    })
    .map(Some)
    .map_err(|e| ApiError::Internal(format!("cannot serialise a geo hint: {e}")))
}

fn geo_anchor(cloud: &PointCloud) -> [f64; 3] {
    let known: Vec<&nalgebra::Point3<f64>> = cloud
        .points()
        .iter()
        .zip(cloud.viewpoints())
        .filter(|(p, v)| p != v)
        .map(|(_, v)| v)
        .collect();
    let from = if known.is_empty() {
        cloud.points().iter().collect()
    } else {
        known
    };
    let n = from.len().max(1) as f64;
    let c = from
        .iter()
        .fold(nalgebra::Vector3::zeros(), |a, p| a + p.coords)
        / n;
    [c.x, c.y, c.z]
}

/// A map's labels, sorted by key.
pub type Labels = std::collections::BTreeMap<String, String>;

/// Most labels on one map.
pub const MAX_LABELS: usize = 32;

/// Checks labels: at most [`MAX_LABELS`]; keys 1–63 characters of `[a-z0-9_-]` starting with a
/// letter; values at most 128 printable ASCII characters without spaces, `,` or `=` (so that
/// `k=v,k2=v2` can carry them in a URL).
pub fn check_labels(labels: &Labels) -> Result<(), ApiError> {
    if labels.len() > MAX_LABELS {
        return Err(ApiError::InvalidArgument(format!(
            "{} labels, at most {MAX_LABELS}",
            labels.len()
        )));
    }
    for (k, v) in labels {
        let key_ok = (1..=63).contains(&k.len())
            && k.starts_with(|c: char| c.is_ascii_lowercase())
            && k.chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-');
        if !key_ok {
            return Err(ApiError::InvalidArgument(format!(
                "label key {:?} must be 1–63 characters of [a-z0-9_-] starting with a letter",
                k.chars().take(64).collect::<String>()
            )));
        }
        let value_ok = v.len() <= 128
            && v.chars()
                .all(|c| c.is_ascii_graphic() && c != ',' && c != '=');
        if !value_ok {
            return Err(ApiError::InvalidArgument(format!(
                "label {k}: value must be at most 128 printable ASCII characters without \
                 spaces, ',' or '='"
            )));
        }
    }
    Ok(())
}

/// Labels written as `k=v,k2=v2` (a URL query value); empty: none. Their shape is checked
/// where every front end's labels are ([`check_labels`], in the app).
pub fn parse_labels(text: &str) -> Result<Labels, ApiError> {
    let mut labels = Labels::new();
    for item in text.split(',').filter(|s| !s.is_empty()) {
        let (k, v) = item.split_once('=').ok_or_else(|| {
            ApiError::InvalidArgument(format!(
                "labels: {:?} is not key=value",
                item.chars().take(64).collect::<String>()
            ))
        })?;
        if labels.insert(k.to_string(), v.to_string()).is_some() {
            return Err(ApiError::InvalidArgument(format!(
                "labels: key {k:?} given twice"
            )));
        }
    }
    Ok(labels)
}

/// Checks a map name: at most 256 characters, no control characters (names end up in logs,
/// terminals and operator pages). Returns it trimmed.
fn check_name(name: &str) -> Result<String, ApiError> {
    let name = name.trim().to_string();
    if name.chars().count() > 256 {
        return Err(ApiError::InvalidArgument(
            "map name longer than 256 characters".into(),
        ));
    }
    if name.contains('\u{FFFD}') {
        return Err(ApiError::InvalidArgument(
            "map name is not valid UTF-8 (it holds a replacement character, e.g. from \
             percent-encoded bytes such as %FF)"
                .into(),
        ));
    }
    if let Some(c) = name.chars().find(|c| c.is_control()) {
        return Err(ApiError::InvalidArgument(format!(
            "map name contains the control character {:?}",
            c
        )));
    }
    Ok(name)
}

fn labels_json(labels: &Labels) -> Result<String, ApiError> {
    serde_json::to_string(labels)
        .map_err(|e| ApiError::Internal(format!("cannot serialise labels: {e}")))
}

/// Longest idempotency key, characters.
pub const MAX_IDEMPOTENCY_KEY: usize = 128;

/// An idempotency key: 1 to [`MAX_IDEMPOTENCY_KEY`] printable ASCII characters, no spaces.
pub fn check_idempotency_key(key: &str) -> Result<(), ApiError> {
    if key.is_empty()
        || key.len() > MAX_IDEMPOTENCY_KEY
        || !key.bytes().all(|b| b.is_ascii_graphic())
    {
        return Err(ApiError::InvalidArgument(format!(
            "Idempotency-Key must be 1 to {MAX_IDEMPOTENCY_KEY} printable ASCII characters \
             without spaces"
        )));
    }
    Ok(())
}

impl AppState {
    /// Parses, validates and stores an upload, then queues automatic merging.
    pub async fn upload(&self, p: &Principal, input: UploadInput) -> Result<pb::Map, ApiError> {
        require_write(p)?;
        let UploadMeta {
            name,
            labels,
            geo_point,
            device_frame,
            auto_merge,
        } = self.upload_meta(&input)?;
        let bytes = input.data.len() as u64;
        if bytes > self.config.limits.max_upload_bytes {
            self.metrics.upload_rejected.fetch_add(1, Ordering::Relaxed);
            return Err(upload_too_large(
                BodySize::Declared(bytes),
                self.config.limits.max_upload_bytes,
            ));
        }
        let key = input.idempotency_key;
        if let Some(k) = &key {
            check_idempotency_key(k)?;
        }
        // A tenant at its map count is refused before the body is parsed (the bound itself is
        // enforced when the map is stored; a replayed idempotent upload is not a new map).
        if key.is_none() {
            let usage = self.store.usage(&p.tenant_id).await?;
            if let Some(bound) = usage.exceeded_by(0, &self.map_quota()) {
                return Err(self.over_quota(p, bound));
            }
        }
        let max_points = self.config.limits.max_points;
        let data = input.data;
        let with_digest = key.is_some();
        let (digest, parsed) = tokio::task::spawn_blocking(move || {
            let _span = tracing::info_span!("parse_upload", bytes).entered();
            let digest = with_digest.then(|| data.digest());
            let parsed = ingest::parse(&data, max_points).map(|(cloud, format)| {
                let d = GlobalDescriptor::compute(&cloud);
                (cloud, format, d)
            });
            (digest, parsed)
        })
        .await
        .map_err(|e| ApiError::Internal(format!("upload parser crashed: {e}")))?;
        let idempotency = key.as_deref().zip(digest.as_deref());
        if let Some((k, d)) = idempotency {
            if let Some(found) = self.store.upload_key(&p.tenant_id, k).await? {
                return self.replay(p, k, d, found, (&name, &labels)).await;
            }
        }
        let (cloud, format, descriptor) = match parsed {
            Ok(v) => v,
            Err(e) => {
                self.metrics.upload_rejected.fetch_add(1, Ordering::Relaxed);
                return Err(e.into());
            }
        };
        let name = if name.is_empty() {
            format!("map-{}", crate::store::now_ms())
        } else {
            name
        };
        let descriptor_json = serde_json::to_string(&descriptor)
            .map_err(|e| ApiError::Internal(format!("cannot serialise a descriptor: {e}")))?;
        let geo_json = geo_hint_json(geo_point, input.geo.as_ref(), &cloud)?;
        let meta = self
            .store
            .insert_map(NewMap {
                tenant_id: &p.tenant_id,
                name: &name,
                format,
                cloud: &cloud,
                descriptor: &descriptor_json,
                labels: &labels,
                geo: geo_json.as_deref(),
                device_frame: device_frame.as_deref(),
                idempotency,
                quota: self.map_quota(),
            })
            .await?;
        let meta = match meta {
            Inserted::Map(m) => m,
            Inserted::OverQuota(bound) => return Err(self.over_quota(p, bound)),
            Inserted::KeyTaken(found) => {
                let (k, d) = idempotency.unwrap_or_default();
                return self.replay(p, k, d, found, (&name, &labels)).await;
            }
        };
        self.metrics.uploads.fetch_add(1, Ordering::Relaxed);
        self.metrics
            .upload_bytes
            .fetch_add(bytes, Ordering::Relaxed);
        let jobs = if auto_merge {
            self.merge_stored_upload(p, &meta, &descriptor, key.as_deref())
                .await?
        } else {
            Vec::new()
        };
        tracing::info!(map_id = %meta.id, tenant = %p.tenant_name, points = meta.num_points, format, "map stored");
        self.emit(&p.tenant_id, ChangeKind::MapAdded, &meta.id, "");
        Ok(convert::map_to_pb(&meta, jobs))
    }

    /// An upload's metadata, checked (each refusal names its field): its name, labels (JSON),
    /// geo position, device frame (JSON) and whether it merges automatically.
    fn upload_meta(&self, input: &UploadInput) -> Result<UploadMeta, ApiError> {
        let name = check_name(&input.name)?;
        check_labels(&input.labels)?;
        let labels = labels_json(&input.labels)?;
        let geo_point = input.geo.as_ref().map(check_geo).transpose()?;
        let device_frame = input
            .device_frame
            .as_ref()
            .map(check_device_frame)
            .transpose()?
            .map(|f| serde_json::to_string(&f))
            .transpose()
            .map_err(|e| ApiError::Internal(format!("cannot serialise a device frame: {e}")))?;
        let auto_merge = match (input.auto_merge, self.config.merge.auto) {
            (Some(true), false) => {
                return Err(ApiError::InvalidArgument(
                    "auto_merge=true, but automatic merging is off on this server \
                     (merge.auto = false)"
                        .into(),
                ))
            }
            (asked, default) => asked.unwrap_or(default),
        };
        Ok(UploadMeta {
            name,
            labels,
            geo_point,
            device_frame,
            auto_merge,
        })
    }

    /// Queues the merge of a stored upload and records its jobs under its idempotency `key`.
    /// When queueing fails the upload is undone (not acknowledged, so a retry stores it once).
    async fn merge_stored_upload(
        &self,
        p: &Principal,
        meta: &MapMeta,
        descriptor: &GlobalDescriptor,
        key: Option<&str>,
    ) -> Result<Vec<String>, ApiError> {
        let jobs = match self.queue_auto_merge(p, meta, descriptor).await {
            Ok(jobs) => jobs,
            Err(e) => {
                if let Err(d) = self.store.delete_map(&p.tenant_id, &meta.id).await {
                    tracing::error!(map_id = %meta.id, error = %d, "cannot undo an upload");
                }
                return Err(e);
            }
        };
        if let (Some(k), false) = (key, jobs.is_empty()) {
            // A failure here costs a replay only its job ids, not its map.
            if let Err(e) = self.store.set_upload_key_jobs(&p.tenant_id, k, &jobs).await {
                tracing::error!(map_id = %meta.id, error = %e, "cannot record the merge jobs of an idempotency key");
            }
        }
        Ok(jobs)
    }

    /// The 429 of an upload past the tenant's map quota.
    fn over_quota(&self, p: &Principal, bound: QuotaBound) -> ApiError {
        self.metrics.quota_rejected.fetch_add(1, Ordering::Relaxed);
        self.metrics.upload_rejected.fetch_add(1, Ordering::Relaxed);
        let message = match bound {
            QuotaBound::Maps { limit } => format!(
                "tenant {:?} stores {limit} maps (quota.max_maps = {limit}); delete maps first",
                p.tenant_name
            ),
            QuotaBound::StoredBytes {
                limit,
                used,
                needed,
            } => format!(
                "tenant {:?} stores {used} bytes of geometry and this map needs {needed} more \
                 (quota.max_stored_bytes = {limit}); delete maps first",
                p.tenant_name
            ),
        };
        ApiError::Busy {
            message,
            retry_after_s: self.config.jobs.retry_after_s,
        }
    }

    /// The answer to a retried upload: the map its idempotency key stored, with that upload's
    /// merge jobs; 409 when the key was used for other bytes, or for the same bytes with
    /// another name (a non-empty one) or other labels: a retry repeats its request exactly,
    /// and a change is made with `PATCH` / `UpdateMap`, never lost silently.
    async fn replay(
        &self,
        p: &Principal,
        key: &str,
        digest: &str,
        found: UploadKey,
        (name, labels): (&str, &str),
    ) -> Result<pb::Map, ApiError> {
        if found.body_sha256 != digest {
            return Err(ApiError::Conflict(format!(
                "Idempotency-Key {key:?} was used for a different upload (map {})",
                found.map_id
            )));
        }
        let meta = self
            .store
            .get_map(&p.tenant_id, &found.map_id)
            .await?
            .ok_or_else(|| ApiError::not_found("map", &found.map_id))?;
        if (!name.is_empty() && meta.name != name) || meta.labels != labels {
            return Err(ApiError::Conflict(format!(
                "Idempotency-Key {key:?} was used for the same bytes with another name or other \
                 labels (map {}, name {:?}, labels {}): retry with the same request, or change \
                 the map with PATCH /maps/{{id}}",
                meta.id, meta.name, meta.labels
            )));
        }
        tracing::info!(map_id = %meta.id, "idempotent upload replayed");
        Ok(convert::map_to_pb(&meta, found.merge_job_ids))
    }

    /// The maps a new map `meta` (already stored) is registered against: every other map of
    /// the tenant while there are at most `merge.all_candidates_up_to`, else the `merge.top_k`
    /// nearest by descriptor and words, leaving out maps whose geo hints are too far.
    pub async fn merge_candidates(
        &self,
        tenant_id: &str,
        meta: &MapMeta,
        descriptor: &GlobalDescriptor,
    ) -> Result<Vec<String>, ApiError> {
        let all = self.descriptors.of_tenant(&self.store, tenant_id).await?;
        // Maps whose geo hints are too far from this one's cannot show its place.
        let far: std::collections::HashSet<String> = match convert::geo_hint(meta) {
            None => Default::default(),
            Some(here) => self
                .store
                .list_maps(tenant_id)
                .await?
                .iter()
                .filter(|m| {
                    convert::geo_hint(m)
                        .is_some_and(|h| !here.may_overlap(&h, self.config.merge.geo_radius_m))
                })
                .map(|m| m.id.clone())
                .collect(),
        };
        let others: Vec<(String, std::sync::Arc<GlobalDescriptor>)> = all
            .into_iter()
            .filter(|(id, _)| id != &meta.id && !far.contains(id))
            .collect();
        if !far.is_empty() {
            tracing::info!(map_id = %meta.id, excluded = far.len(), "geo hint narrowed the merge candidates");
        }
        let refs: Vec<&GlobalDescriptor> = others.iter().map(|(_, d)| d.as_ref()).collect();
        let chosen = policy::candidates(descriptor, &refs, &self.config.merge.candidates());
        Ok(chosen.into_iter().map(|k| others[k].0.clone()).collect())
    }

    /// Queues registrations of a new map against its [`AppState::merge_candidates`]
    /// ([`policy::candidates`]; descriptors from [`crate::descriptors`]). They are the server's
    /// backlog ([`JobKind::Merge`]): never refused for a full queue, so an upload that storage
    /// and the per-upload limits allow is accepted however many other maps are still merging.
    async fn queue_auto_merge(
        &self,
        p: &Principal,
        meta: &MapMeta,
        descriptor: &GlobalDescriptor,
    ) -> Result<Vec<String>, ApiError> {
        let targets = self
            .merge_candidates(&p.tenant_id, meta, descriptor)
            .await?;
        let mode = self.config.registration.mode;
        let requests = targets
            .into_iter()
            .map(|target| {
                serde_json::to_vec(&RegisterJob {
                    source_map_id: Some(meta.id.clone()),
                    target_map_id: Some(target),
                    mode,
                    method: self.config.registration.method,
                    origin: Origin::Auto,
                    source_frame: None,
                    target_frame: None,
                })
                .map_err(|e| ApiError::Internal(format!("cannot serialise a merge job: {e}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let ids: Vec<String> = match self
            .store
            .enqueue_jobs(
                &p.tenant_id,
                JobKind::Merge,
                &requests,
                self.config.jobs.max_attempts,
                None,
            )
            .await?
        {
            Enqueued::Job(jobs) => jobs.into_iter().map(|j| j.id).collect(),
            Enqueued::Full { .. } => {
                return Err(ApiError::Internal(
                    "an unbounded enqueue was refused as full".into(),
                ))
            }
        };
        if !ids.is_empty() {
            self.queue_notify.notify_waiters();
            tracing::info!(map_id = %meta.id, jobs = ids.len(), "automatic merge queued");
        }
        Ok(ids)
    }

    pub async fn get_map(&self, p: &Principal, id: &str) -> Result<pb::Map, ApiError> {
        let tenant = self.read_scope(p, Object::Map, id).await?;
        let m = self
            .store
            .get_map(&tenant, id)
            .await?
            .ok_or_else(|| ApiError::not_found("map", id))?;
        Ok(convert::map_to_pb(&m, Vec::new()))
    }

    /// One page of the tenant's maps, oldest first ([`pb::ListMapsRequest`]'s rules). The page
    /// token names the last map's sequence number, so a listing stays consistent while maps
    /// are added (they appear on later pages) or deleted (skipped). Sequence numbers are
    /// `MAX + 1` at insert, so a map stored right after the newest one was deleted reuses its
    /// number and is missed by a listing already past it.
    pub async fn list_maps(
        &self,
        p: &Principal,
        req: &pb::ListMapsRequest,
    ) -> Result<pb::ListMapsResponse, ApiError> {
        let size = paging::page_size(req.page_size, self.config.limits.max_page_size)?;
        let after = match req.page_token.as_str() {
            "" => None,
            t => Some(paging::parse_map_token(t)?),
        };
        check_labels(&req.labels)?;
        let filter: Vec<(&str, &str)> = req
            .labels
            .iter()
            .map(|(k, v)| (k.as_str(), v.as_str()))
            .collect();
        // One more than the page: whether there is a next page.
        let mut maps = self
            .store
            .list_maps_after(&p.tenant_id, after, &filter, size + 1)
            .await?;
        let next_page_token = paging::cut_page(&mut maps, size, |last| paging::map_token(last.seq));
        Ok(pb::ListMapsResponse {
            maps: maps
                .iter()
                .map(|m| convert::map_to_pb(m, Vec::new()))
                .collect(),
            next_page_token,
        })
    }

    /// Renames a map, replaces its labels and/or sets or clears its device frame
    /// ([`pb::UpdateMapRequest`]); a rename shows in the graph, so watchers get a
    /// `map_updated` event. A new device frame applies to registrations made after it.
    pub async fn update_map(
        &self,
        p: &Principal,
        req: &pb::UpdateMapRequest,
    ) -> Result<pb::Map, ApiError> {
        require_write(p)?;
        let name = match &req.name {
            Some(n) => {
                let n = check_name(n)?;
                if n.is_empty() {
                    return Err(ApiError::InvalidArgument(
                        "map name must not be empty".into(),
                    ));
                }
                Some(n)
            }
            None => None,
        };
        let labels = match &req.labels {
            Some(l) => {
                check_labels(&l.values)?;
                Some(labels_json(&l.values)?)
            }
            None => None,
        };
        let device_frame = match (&req.device_frame, req.clear_device_frame) {
            (Some(_), true) => {
                return Err(ApiError::InvalidArgument(
                    "device_frame and clear_device_frame together: give one".into(),
                ))
            }
            (Some(f), false) => Some(Some(
                serde_json::to_string(&check_device_frame(f)?).map_err(|e| {
                    ApiError::Internal(format!("cannot serialise a device frame: {e}"))
                })?,
            )),
            (None, true) => Some(None),
            (None, false) => None,
        };
        let meta = self
            .store
            .update_map(
                &p.tenant_id,
                &req.id,
                name.as_deref(),
                labels.as_deref(),
                device_frame.as_ref().map(Option::as_deref),
            )
            .await?
            .ok_or_else(|| ApiError::not_found("map", &req.id))?;
        self.emit(&p.tenant_id, ChangeKind::MapUpdated, &meta.id, "");
        Ok(convert::map_to_pb(&meta, Vec::new()))
    }

    pub async fn delete_map(
        &self,
        p: &Principal,
        id: &str,
    ) -> Result<pb::DeleteMapResponse, ApiError> {
        require_write(p)?;
        if !self.store.delete_map(&p.tenant_id, id).await? {
            return Err(ApiError::not_found("map", id));
        }
        self.prepared.forget(id);
        tracing::info!(map_id = %id, "map deleted");
        self.emit(&p.tenant_id, ChangeKind::MapDeleted, id, "");
        Ok(pb::DeleteMapResponse { deleted: true })
    }

    /// The map's points as a binary PLY (points, normals when stored; viewpoints as extra
    /// properties when the PLY writer keeps them).
    pub async fn map_ply(&self, p: &Principal, id: &str) -> Result<Vec<u8>, ApiError> {
        let tenant = self.read_scope(p, Object::Map, id).await?;
        let cloud = self
            .store
            .load_cloud(&tenant, id)
            .await?
            .ok_or_else(|| ApiError::not_found("map", id))?;
        tokio::task::spawn_blocking(move || ingest::to_ply(&cloud))
            .await
            .map_err(|e| ApiError::Internal(format!("PLY writer crashed: {e}")))?
    }
}

/// How big a refused body is: its declared length (`Content-Length`, or the whole upload
/// in hand), or how much had arrived when it passed the limit (a body without a length).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodySize {
    Declared(u64),
    AtLeast(u64),
}

impl std::fmt::Display for BodySize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Declared(n) => write!(f, "{n} bytes"),
            Self::AtLeast(n) => write!(f, "at least {n} bytes"),
        }
    }
}

/// The 413 of an upload of `size` over `limits.max_upload_bytes` = `limit`.
pub fn upload_too_large(size: BodySize, limit: u64) -> ApiError {
    ApiError::TooLarge(format!(
        "upload of {size} exceeds limits.max_upload_bytes = {limit}"
    ))
}
