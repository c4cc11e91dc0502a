//! Maps: upload (parse, validate, store, then queue automatic merging), read, list, delete and
//! export as PLY.

use std::sync::atomic::Ordering;

use colabsfm_proto::v1 as pb;
use model::merge::descriptor::GlobalDescriptor;
use model::merge::policy;

use super::{AppState, ChangeKind, RegisterJob};
use crate::convert;
use crate::error::ApiError;
use crate::ingest::{self, UploadData};
use crate::store::{Enqueued, JobKind, MapMeta, NewMap, Origin, Principal};

/// An upload, as received by a front end.
#[derive(Debug)]
pub struct UploadInput {
    pub name: String,
    pub data: UploadData,
    pub auto_merge: Option<bool>,
}

impl AppState {
    /// Parses, validates and stores an upload, then queues automatic merging.
    pub async fn upload(&self, p: &Principal, input: UploadInput) -> Result<pb::Map, ApiError> {
        let name = input.name.trim().to_string();
        if name.chars().count() > 256 {
            return Err(ApiError::InvalidArgument(
                "map name longer than 256 characters".into(),
            ));
        }
        // Names end up in logs, terminals and operator pages: no NUL, escapes or line breaks.
        if let Some(c) = name.chars().find(|c| c.is_control()) {
            return Err(ApiError::InvalidArgument(format!(
                "map name contains the control character {:?}",
                c
            )));
        }
        let bytes = input.data.len() as u64;
        if bytes > self.config.limits.max_upload_bytes {
            self.metrics.upload_rejected.fetch_add(1, Ordering::Relaxed);
            return Err(too_large_upload(bytes, self.config.limits.max_upload_bytes));
        }
        let max_points = self.config.limits.max_points;
        let data = input.data;
        let parsed = tokio::task::spawn_blocking(move || {
            let _span = tracing::info_span!("parse_upload", bytes).entered();
            ingest::parse(&data, max_points).map(|(cloud, format)| {
                let d = GlobalDescriptor::compute(&cloud);
                (cloud, format, d)
            })
        })
        .await
        .map_err(|e| ApiError::Internal(format!("upload parser crashed: {e}")))?;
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
        let meta = self
            .store
            .insert_map(NewMap {
                tenant_id: &p.tenant_id,
                name: &name,
                format,
                cloud: &cloud,
                descriptor: &descriptor_json,
            })
            .await?;
        self.metrics.uploads.fetch_add(1, Ordering::Relaxed);
        self.metrics
            .upload_bytes
            .fetch_add(bytes, Ordering::Relaxed);
        tracing::info!(map_id = %meta.id, tenant = %p.tenant_name, points = meta.num_points, format, "map stored");
        self.emit(&p.tenant_id, ChangeKind::MapAdded, &meta.id, "");
        let jobs = if input.auto_merge.unwrap_or(self.config.merge.auto) {
            self.queue_auto_merge(p, &meta, &descriptor).await?
        } else {
            Vec::new()
        };
        Ok(convert::map_to_pb(&meta, jobs))
    }

    /// Queues registrations of a new map against candidate maps of its tenant: all of them
    /// while there are at most `merge.all_candidates_up_to`, else the `merge.top_k` nearest by
    /// global descriptor. These jobs are not refused when the queue is full (they are bounded
    /// by K per upload).
    async fn queue_auto_merge(
        &self,
        p: &Principal,
        meta: &MapMeta,
        descriptor: &GlobalDescriptor,
    ) -> Result<Vec<String>, ApiError> {
        let all = self.store.map_descriptors(&p.tenant_id).await?;
        let others: Vec<(String, GlobalDescriptor)> = all
            .into_iter()
            .filter(|(id, _)| id != &meta.id)
            .filter_map(|(id, d)| serde_json::from_str(&d).ok().map(|d| (id, d)))
            .collect();
        let refs: Vec<&GlobalDescriptor> = others.iter().map(|(_, d)| d).collect();
        let chosen = policy::candidates(descriptor, &refs, &self.config.merge.candidates());
        let mode = self.config.registration.mode;
        let mut ids = Vec::new();
        for k in chosen {
            let job = RegisterJob {
                source_map_id: Some(meta.id.clone()),
                target_map_id: Some(others[k].0.clone()),
                mode,
                method: self.config.registration.method,
                origin: Origin::Auto,
            };
            let req = serde_json::to_vec(&job)
                .map_err(|e| ApiError::Internal(format!("cannot serialise a merge job: {e}")))?;
            if let Enqueued::Job(j) = self
                .store
                .enqueue_job(
                    &p.tenant_id,
                    JobKind::Register,
                    &req,
                    &[],
                    self.config.jobs.max_attempts,
                    None,
                )
                .await?
            {
                ids.push(j.id);
            }
        }
        if !ids.is_empty() {
            self.queue_notify.notify_waiters();
            tracing::info!(map_id = %meta.id, jobs = ids.len(), "automatic merge queued");
        }
        Ok(ids)
    }

    pub async fn get_map(&self, p: &Principal, id: &str) -> Result<pb::Map, ApiError> {
        let m = self
            .store
            .get_map(&p.tenant_id, id)
            .await?
            .ok_or_else(|| ApiError::not_found("map", id))?;
        Ok(convert::map_to_pb(&m, Vec::new()))
    }

    pub async fn list_maps(&self, p: &Principal) -> Result<pb::ListMapsResponse, ApiError> {
        let maps = self.store.list_maps(&p.tenant_id).await?;
        Ok(pb::ListMapsResponse {
            maps: maps
                .iter()
                .map(|m| convert::map_to_pb(m, Vec::new()))
                .collect(),
        })
    }

    pub async fn delete_map(
        &self,
        p: &Principal,
        id: &str,
    ) -> Result<pb::DeleteMapResponse, ApiError> {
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
        let cloud = self
            .store
            .load_cloud(&p.tenant_id, id)
            .await?
            .ok_or_else(|| ApiError::not_found("map", id))?;
        tokio::task::spawn_blocking(move || ingest::to_ply(&cloud))
            .await
            .map_err(|e| ApiError::Internal(format!("PLY writer crashed: {e}")))?
    }
}

fn too_large_upload(got: u64, limit: u64) -> ApiError {
    ApiError::TooLarge(format!(
        "upload of {got} bytes exceeds limits.max_upload_bytes = {limit}"
    ))
}

/// Error of an upload that exceeded the byte limit while being received.
pub fn upload_too_large(got: u64, limit: u64) -> ApiError {
    too_large_upload(got, limit)
}
