//! Per-tenant request rate limit (`quota.requests_per_s`, `quota.burst`): one token bucket per
//! tenant, shared by REST and gRPC. A request takes one token; an empty bucket answers how long
//! until the next token, which becomes the 429's Retry-After.
//!
//! Memory is bounded by the number of tenants that made a request recently: buckets that have
//! refilled completely carry no state and are dropped when the table grows past
//! [`PRUNE_AT`] entries.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Table size past which full buckets are dropped.
const PRUNE_AT: usize = 4096;

#[derive(Debug, Clone, Copy)]
struct Bucket {
    /// Tokens at `at` (≤ burst).
    tokens: f64,
    at: Instant,
}

/// Token buckets keyed by tenant id.
#[derive(Debug)]
pub struct RateLimiter {
    /// Tokens per second (> 0).
    rate: f64,
    /// Bucket size (≥ 1).
    burst: f64,
    buckets: Mutex<HashMap<String, Bucket>>,
}

impl RateLimiter {
    /// `rate`: sustained requests per second (> 0); `burst`: bucket size (≥ 1). Both are
    /// checked by the configuration's `validate`.
    pub fn new(rate: f64, burst: u32) -> Self {
        Self {
            rate: rate.max(f64::MIN_POSITIVE),
            burst: f64::from(burst.max(1)),
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Takes one token of `tenant`'s bucket at time `now`; `Err(wait)` when it is empty (`wait`:
    /// until a token is available).
    pub fn check_at(&self, tenant: &str, now: Instant) -> Result<(), Duration> {
        let mut buckets = match self.buckets.lock() {
            Ok(b) => b,
            // A panic while holding the lock leaves only counters behind: keep using them.
            Err(poisoned) => poisoned.into_inner(),
        };
        if buckets.len() >= PRUNE_AT && !buckets.contains_key(tenant) {
            let (rate, burst) = (self.rate, self.burst);
            buckets.retain(|_, b| refilled(b, now, rate, burst) < burst);
        }
        let b = buckets.entry(tenant.to_string()).or_insert(Bucket {
            tokens: self.burst,
            at: now,
        });
        let tokens = refilled(b, now, self.rate, self.burst);
        if tokens >= 1.0 {
            *b = Bucket {
                tokens: tokens - 1.0,
                at: now,
            };
            Ok(())
        } else {
            *b = Bucket { tokens, at: now };
            Err(Duration::from_secs_f64((1.0 - tokens) / self.rate))
        }
    }

    /// [`RateLimiter::check_at`] now.
    pub fn check(&self, tenant: &str) -> Result<(), Duration> {
        self.check_at(tenant, Instant::now())
    }
}

fn refilled(b: &Bucket, now: Instant, rate: f64, burst: f64) -> f64 {
    let dt = now.saturating_duration_since(b.at).as_secs_f64();
    (b.tokens + dt * rate).min(burst)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn burst_then_rate_per_tenant() {
        let r = RateLimiter::new(10.0, 3);
        let t0 = Instant::now();
        for _ in 0..3 {
            assert!(r.check_at("a", t0).is_ok());
        }
        let wait = r.check_at("a", t0).unwrap_err();
        assert!((wait.as_secs_f64() - 0.1).abs() < 1e-9, "{wait:?}");
        // Another tenant has its own bucket.
        assert!(r.check_at("b", t0).is_ok());
        // 0.25 s later: 2.5 tokens came back, two requests pass, the third waits 0.05 s.
        let t1 = t0 + Duration::from_millis(250);
        assert!(r.check_at("a", t1).is_ok());
        assert!(r.check_at("a", t1).is_ok());
        let wait = r.check_at("a", t1).unwrap_err();
        assert!((wait.as_secs_f64() - 0.05).abs() < 1e-6, "{wait:?}");
        // A long pause refills to the burst, not beyond.
        let t2 = t1 + Duration::from_secs(60);
        for _ in 0..3 {
            assert!(r.check_at("a", t2).is_ok());
        }
        assert!(r.check_at("a", t2).is_err());
    }

    #[test]
    fn full_buckets_are_pruned() {
        let r = RateLimiter::new(1000.0, 1);
        let t0 = Instant::now();
        for i in 0..PRUNE_AT {
            assert!(r.check_at(&format!("t{i}"), t0).is_ok());
        }
        let later = t0 + Duration::from_secs(1);
        assert!(r.check_at("new", later).is_ok());
        assert_eq!(r.buckets.lock().unwrap().len(), 1);
    }
}
