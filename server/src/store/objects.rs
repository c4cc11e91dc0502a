//! Map geometry outside the database rows: an object store (the `object_store` crate) that
//! holds each map's encoded cloud (`codec.rs` layout) under `maps/<tenant id>/<map id>`.
//!
//! Chosen by `storage.objects`: empty keeps the geometry in `maps.cloud` (the embedded default,
//! one file to back up); `file:///ABSOLUTE/PATH` keeps it in that folder (created owner-only),
//! which every replica must see at the same path (one node, or a shared volume);
//! `s3://BUCKET[/PREFIX]` keeps it in an S3-compatible bucket, with the endpoint, region and
//! credentials from the standard `AWS_*` environment variables (`AWS_ENDPOINT`,
//! `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_DEFAULT_REGION`, `AWS_ALLOW_HTTP=true`
//! for a plain-HTTP endpoint), so secrets never sit in the configuration file.
//!
//! Invariants kept by [`super::Store`]: an object is written before the row that names it
//! (`maps.cloud_object`) and removed after that row is deleted, so no row names a missing
//! object. An upload that fails between the two leaves an orphan object, which
//! [`super::Store::sweep_objects`] removes once it is older than any upload can take.

use std::sync::Arc;

use object_store::aws::AmazonS3Builder;
use object_store::local::LocalFileSystem;
use object_store::path::Path;
use object_store::prefix::PrefixStore;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};
use tokio_stream::StreamExt;

use super::StoreError;

/// The variable that names an S3 bucket URL (`s3://BUCKET`) for the tests that need one.
pub const TEST_S3_ENV: &str = "COLABSFM_TEST_S3";

/// Where a map's geometry lives in the object store.
pub fn map_key(tenant_id: &str, map_id: &str) -> String {
    format!("maps/{tenant_id}/{map_id}")
}

/// A `storage.objects` URL, parsed (no side effects: the configuration checks it at load).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ObjectsUrl {
    /// `file:///ABSOLUTE/PATH`: a local (or shared) folder.
    File(std::path::PathBuf),
    /// `s3://BUCKET[/PREFIX]`: keys under `PREFIX` (may be empty) in an S3-compatible bucket.
    S3 { bucket: String, prefix: String },
}

impl ObjectsUrl {
    pub fn parse(url: &str) -> Result<Self, StoreError> {
        let bad = || StoreError::ObjectsUrl(url.to_string());
        if let Some(rest) = url.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            if bucket.is_empty() {
                return Err(bad());
            }
            return Ok(Self::S3 {
                bucket: bucket.to_string(),
                prefix: prefix.trim_matches('/').to_string(),
            });
        }
        match url.strip_prefix("file://").map(std::path::Path::new) {
            Some(dir) if dir.is_absolute() => Ok(Self::File(dir.to_path_buf())),
            _ => Err(bad()),
        }
    }
}

/// An object store opened from `storage.objects`.
#[derive(Debug, Clone)]
pub struct Objects {
    inner: Arc<dyn ObjectStore>,
}

/// One stored object: its key and when it was last written (ms since the Unix epoch).
#[derive(Debug, Clone, PartialEq)]
pub struct Listed {
    pub key: String,
    pub modified_ms: i64,
}

impl Objects {
    /// Opens `url` ([`ObjectsUrl`]): a folder is created owner-only when missing; S3 takes its
    /// connection settings from `AWS_*` variables, and nothing is contacted until the first
    /// request (readiness and the first upload tell).
    pub fn open(url: &str) -> Result<Self, StoreError> {
        let opened = |e: object_store::Error| StoreError::Objects(format!("open {url}: {e}"));
        let inner: Arc<dyn ObjectStore> = match ObjectsUrl::parse(url)? {
            ObjectsUrl::File(dir) => {
                super::create_private_dir(&dir)?;
                Arc::new(
                    LocalFileSystem::new_with_prefix(&dir)
                        .map_err(opened)?
                        .with_automatic_cleanup(true),
                )
            }
            ObjectsUrl::S3 { bucket, prefix } => {
                let s3 = AmazonS3Builder::from_env()
                    .with_bucket_name(bucket)
                    .build()
                    .map_err(opened)?;
                if prefix.is_empty() {
                    Arc::new(s3)
                } else {
                    Arc::new(PrefixStore::new(s3, Self::path(&prefix)?))
                }
            }
        };
        Ok(Self { inner })
    }

    fn path(key: &str) -> Result<Path, StoreError> {
        Path::parse(key).map_err(|e| StoreError::Objects(format!("object key {key:?}: {e}")))
    }

    /// Writes (or replaces) the object `key`.
    pub async fn put(&self, key: &str, bytes: Vec<u8>) -> Result<(), StoreError> {
        self.inner
            .put(&Self::path(key)?, PutPayload::from(bytes))
            .await
            .map_err(|e| StoreError::Objects(format!("write {key}: {e}")))?;
        Ok(())
    }

    /// Reads the object `key`; a missing one is `Corrupt` (a row names it).
    pub async fn get(&self, key: &str) -> Result<Vec<u8>, StoreError> {
        let got = match self.inner.get(&Self::path(key)?).await {
            Ok(got) => got,
            Err(object_store::Error::NotFound { .. }) => {
                return Err(StoreError::Corrupt(format!("object {key} is missing")))
            }
            Err(e) => return Err(StoreError::Objects(format!("read {key}: {e}"))),
        };
        let bytes = got
            .bytes()
            .await
            .map_err(|e| StoreError::Objects(format!("read {key}: {e}")))?;
        Ok(bytes.to_vec())
    }

    /// Deletes the object `key`; deleting a missing one succeeds.
    pub async fn delete(&self, key: &str) -> Result<(), StoreError> {
        match self.inner.delete(&Self::path(key)?).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(StoreError::Objects(format!("delete {key}: {e}"))),
        }
    }

    /// Every object under `prefix`.
    pub async fn list(&self, prefix: &str) -> Result<Vec<Listed>, StoreError> {
        let prefix = Self::path(prefix)?;
        let mut stream = self.inner.list(Some(&prefix));
        let mut out = Vec::new();
        while let Some(meta) = stream.next().await {
            let meta = meta.map_err(|e| StoreError::Objects(format!("list {prefix}: {e}")))?;
            out.push(Listed {
                key: meta.location.to_string(),
                modified_ms: meta.last_modified.timestamp_millis(),
            });
        }
        Ok(out)
    }

    /// Whether the store answers (readiness): lists the map prefix.
    pub async fn ping(&self) -> Result<(), StoreError> {
        let prefix = Self::path("maps")?;
        let mut stream = self.inner.list(Some(&prefix));
        match stream.next().await {
            None | Some(Ok(_)) => Ok(()),
            Some(Err(e)) => Err(StoreError::Objects(format!("list maps: {e}"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Write, read, list, delete (twice), and a missing object reads as `Corrupt`.
    async fn round_trip(o: &Objects) {
        o.ping().await.unwrap();
        o.put(&map_key("t1", "m1"), vec![1, 2, 3]).await.unwrap();
        assert_eq!(o.get(&map_key("t1", "m1")).await.unwrap(), vec![1, 2, 3]);
        let listed = o.list("maps").await.unwrap();
        assert_eq!(listed.len(), 1);
        assert_eq!(listed[0].key, "maps/t1/m1");
        assert!(listed[0].modified_ms > 0);
        o.delete(&map_key("t1", "m1")).await.unwrap();
        o.delete(&map_key("t1", "m1")).await.unwrap();
        assert!(matches!(
            o.get(&map_key("t1", "m1")).await,
            Err(StoreError::Corrupt(_))
        ));
        assert!(o.list("maps").await.unwrap().is_empty());
    }

    #[tokio::test]
    async fn objects_round_trip_list_and_delete() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("file://{}", dir.path().join("objects").display());
        let o = Objects::open(&url).unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(dir.path().join("objects"))
                .unwrap()
                .permissions();
            assert_eq!(mode.mode() & 0o777, 0o700);
        }
        round_trip(&o).await;
        assert!(matches!(
            Objects::open("s3:///x"),
            Err(StoreError::ObjectsUrl(_))
        ));
        assert!(matches!(
            Objects::open("gs://bucket/x"),
            Err(StoreError::ObjectsUrl(_))
        ));
        assert!(matches!(
            Objects::open("file://relative/x"),
            Err(StoreError::ObjectsUrl(_))
        ));
    }

    /// Against a real S3-protocol server when [`TEST_S3_ENV`] names a bucket URL (the
    /// `AWS_*` variables name the server; scripts/test.sh starts one).
    #[tokio::test]
    async fn s3_round_trip_list_and_delete() {
        let Ok(url) = std::env::var(TEST_S3_ENV) else {
            eprintln!("s3_round_trip_list_and_delete: skipped (needs {TEST_S3_ENV})");
            return;
        };
        let o = Objects::open(&format!("{url}/unit-{:016x}", rand::random::<u64>())).unwrap();
        round_trip(&o).await;
    }
}
