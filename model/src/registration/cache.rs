//! Content-addressed caches of per-cloud work: the network's encoder outputs and the FPFH
//! descriptors of a cloud are pure functions of the cloud's exact coordinates (and of the
//! options that shaped them), so a worker that registers the same map again — against another
//! map, or at the next scale of the Sim(3) scale search — can reuse them.
//!
//! Entries are keyed by the SHA-256 of exactly those inputs ([`Key`]), so a hit can never
//! serve results computed from different inputs, and kept least recently used first out.

use std::collections::VecDeque;
use std::sync::Arc;

use nalgebra::{Point3, Vector3};
use sha2::{Digest, Sha256};

/// Builds a cache key: feeds values into SHA-256 in a fixed order. Two keys are equal only
/// if every value fed was bit-identical (up to SHA-256 collisions).
pub struct Key(Sha256);

impl Key {
    /// A key for results of kind `domain` (e.g. "fpfh"), so different caches never share keys.
    pub fn new(domain: &str) -> Self {
        let mut h = Sha256::new();
        h.update((domain.len() as u64).to_le_bytes());
        h.update(domain.as_bytes());
        Self(h)
    }

    /// Feeds a length-prefixed byte string.
    pub fn bytes(mut self, b: &[u8]) -> Self {
        self.0.update((b.len() as u64).to_le_bytes());
        self.0.update(b);
        self
    }

    /// Feeds points (f64, little-endian), length-prefixed.
    pub fn points(self, points: &[Point3<f64>]) -> Self {
        self.f64x3(points.iter().map(|p| &p.coords))
    }

    /// Feeds vectors (f64, little-endian), length-prefixed.
    pub fn vectors(self, vectors: &[Vector3<f64>]) -> Self {
        self.f64x3(vectors.iter())
    }

    /// Feeds the count, then every coordinate of `rows`.
    fn f64x3<'a>(mut self, rows: impl ExactSizeIterator<Item = &'a Vector3<f64>>) -> Self {
        self.0.update((rows.len() as u64).to_le_bytes());
        for row in rows {
            for v in row.iter() {
                self.0.update(v.to_le_bytes());
            }
        }
        self
    }

    /// Feeds f32 triples (little-endian), length-prefixed.
    pub fn f32x3(mut self, rows: &[[f32; 3]]) -> Self {
        self.0.update((rows.len() as u64).to_le_bytes());
        for v in rows.iter().flatten() {
            self.0.update(v.to_le_bytes());
        }
        self
    }

    /// Feeds indices (as u64, little-endian), length-prefixed.
    pub fn indices(mut self, indices: &[usize]) -> Self {
        self.0.update((indices.len() as u64).to_le_bytes());
        for &i in indices {
            self.0.update((i as u64).to_le_bytes());
        }
        self
    }

    pub fn finish(self) -> [u8; 32] {
        self.0.finalize().into()
    }
}

/// A least-recently-used cache of at most `capacity` shared values (0 = caching off), with
/// hit and miss counts since creation.
#[derive(Debug, Clone)]
pub struct ContentCache<V> {
    entries: VecDeque<([u8; 32], Arc<V>)>,
    capacity: usize,
    hits: u64,
    misses: u64,
}

impl<V> ContentCache<V> {
    pub fn new(capacity: usize) -> Self {
        Self {
            entries: VecDeque::new(),
            capacity,
            hits: 0,
            misses: 0,
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Changes the capacity, dropping the least recently used entries that no longer fit.
    pub fn set_capacity(&mut self, capacity: usize) {
        self.capacity = capacity;
        self.entries.truncate(capacity);
    }

    /// Entries held now.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// (hits, misses) since creation.
    pub fn stats(&self) -> (u64, u64) {
        (self.hits, self.misses)
    }

    /// The value under `key`, now the most recently used (counted as a hit).
    pub fn get(&mut self, key: &[u8; 32]) -> Option<Arc<V>> {
        let pos = self.entries.iter().position(|(k, _)| k == key)?;
        let entry = self.entries.remove(pos)?;
        self.hits += 1;
        let value = entry.1.clone();
        self.entries.push_front(entry);
        Some(value)
    }

    /// Keeps `value` under `key` as the most recently used (unless the capacity is 0);
    /// counted as a miss (the caller computed it after [`ContentCache::get`] found nothing).
    pub fn insert(&mut self, key: [u8; 32], value: Arc<V>) {
        self.misses += 1;
        self.entries.retain(|(k, _)| *k != key);
        if self.capacity > 0 {
            self.entries.truncate(self.capacity - 1);
            self.entries.push_front((key, value));
        }
    }

    /// Drops every entry whose value `keep` refuses (e.g. the entries of a deleted map).
    pub fn retain(&mut self, mut keep: impl FnMut(&V) -> bool) {
        self.entries.retain(|(_, v)| keep(v));
    }

    /// The value under `key` (now the most recently used), or the one `compute` makes, which
    /// is kept unless the capacity is 0. A `compute` error is returned and nothing is kept.
    pub fn get_or_insert_with<E>(
        &mut self,
        key: [u8; 32],
        compute: impl FnOnce() -> Result<V, E>,
    ) -> Result<Arc<V>, E> {
        if let Some(value) = self.get(&key) {
            return Ok(value);
        }
        let value = Arc::new(compute()?);
        self.insert(key, value.clone());
        Ok(value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(n: u8) -> [u8; 32] {
        Key::new("test").bytes(&[n]).finish()
    }

    #[test]
    fn hits_reuse_and_the_least_recently_used_goes_first() {
        let mut c: ContentCache<u32> = ContentCache::new(2);
        let computed = std::cell::Cell::new(0);
        let get = |c: &mut ContentCache<u32>, n: u8| {
            *c.get_or_insert_with(key(n), || {
                computed.set(computed.get() + 1);
                Ok::<_, ()>(u32::from(n))
            })
            .expect("no error")
        };
        assert_eq!(get(&mut c, 1), 1);
        assert_eq!(get(&mut c, 2), 2);
        assert_eq!(get(&mut c, 1), 1); // hit; 1 is now the most recent
        assert_eq!(get(&mut c, 3), 3); // evicts 2
        assert_eq!(get(&mut c, 1), 1); // still there
        assert_eq!(get(&mut c, 2), 2); // recomputed
        assert_eq!(computed.get(), 4);
        assert_eq!(c.stats(), (2, 4));
        assert_eq!(c.len(), 2);
    }

    #[test]
    fn capacity_zero_keeps_nothing_and_errors_are_not_kept() {
        let mut c: ContentCache<u32> = ContentCache::new(0);
        c.get_or_insert_with(key(1), || Ok::<_, ()>(1)).expect("ok");
        c.get_or_insert_with(key(1), || Ok::<_, ()>(1)).expect("ok");
        assert_eq!((c.stats(), c.len()), ((0, 2), 0));
        let mut c: ContentCache<u32> = ContentCache::new(4);
        assert!(c.get_or_insert_with(key(1), || Err("no")).is_err());
        assert!(c.is_empty());
        c.set_capacity(1);
        assert_eq!(c.capacity(), 1);
    }

    #[test]
    fn keys_depend_on_every_value_and_on_the_domain() {
        let p = [Point3::new(1.0, 2.0, 3.0)];
        let q = [Point3::new(1.0, 2.0, 3.0 + 1e-12)];
        let a = Key::new("a").points(&p).finish();
        assert_eq!(a, Key::new("a").points(&p).finish());
        assert_ne!(a, Key::new("a").points(&q).finish());
        assert_ne!(a, Key::new("b").points(&p).finish());
        // Length prefixes: moving a value between fields changes the key.
        let x = Key::new("a").indices(&[1, 2]).indices(&[3]).finish();
        let y = Key::new("a").indices(&[1]).indices(&[2, 3]).finish();
        assert_ne!(x, y);
    }
}
