//! Prometheus metrics (text exposition format 0.0.4), kept in atomics.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

/// Upper bounds (seconds) of the latency histograms.
const BUCKETS: [f64; 12] = [
    0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
];

/// A cumulative histogram of durations in seconds.
#[derive(Default)]
pub struct Histogram {
    counts: [AtomicU64; BUCKETS.len()],
    count: AtomicU64,
    /// Sum in microseconds.
    sum_us: AtomicU64,
}

impl Histogram {
    pub fn observe(&self, seconds: f64) {
        for (i, b) in BUCKETS.iter().enumerate() {
            if seconds <= *b {
                self.counts[i].fetch_add(1, Ordering::Relaxed);
            }
        }
        self.count.fetch_add(1, Ordering::Relaxed);
        self.sum_us
            .fetch_add((seconds.max(0.0) * 1e6) as u64, Ordering::Relaxed);
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        for (i, b) in BUCKETS.iter().enumerate() {
            let _ = writeln!(
                out,
                "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {}",
                self.counts[i].load(Ordering::Relaxed)
            );
        }
        let c = self.count.load(Ordering::Relaxed);
        let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {c}");
        let braces = if labels.is_empty() {
            String::new()
        } else {
            format!("{{{labels}}}")
        };
        let _ = writeln!(
            out,
            "{name}_sum{braces} {}",
            self.sum_us.load(Ordering::Relaxed) as f64 / 1e6
        );
        let _ = writeln!(out, "{name}_count{braces} {c}");
    }
}

/// The server's metrics.
#[derive(Default)]
pub struct Metrics {
    /// (protocol, route, status) → count.
    requests: Mutex<BTreeMap<(String, String, String), u64>>,
    pub request_seconds: Histogram,
    pub uploads: AtomicU64,
    pub upload_bytes: AtomicU64,
    pub upload_rejected: AtomicU64,
    pub registrations_accepted: AtomicU64,
    pub registrations_rejected: AtomicU64,
    pub jobs_failed: AtomicU64,
    pub queue_full: AtomicU64,
    /// Requests refused by a tenant quota (rate, maps, stored bytes).
    pub quota_rejected: AtomicU64,
    pub registration_seconds: Histogram,
    /// Lookups of the workers' per-cloud caches: [encoder, fpfh] × [hits, misses].
    cache_lookups: [[AtomicU64; 2]; 2],
}

/// The per-cloud caches of a worker's registrar (see `model::registration::cache`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cache {
    /// The network's encoder outputs.
    Encoder = 0,
    /// FPFH descriptors.
    Fpfh = 1,
}

impl Cache {
    /// Every cache, in index order.
    pub const ALL: [Cache; 2] = [Cache::Encoder, Cache::Fpfh];

    /// The `cache` label of its series.
    pub fn as_str(self) -> &'static str {
        match self {
            Cache::Encoder => "encoder",
            Cache::Fpfh => "fpfh",
        }
    }
}

impl Metrics {
    /// Counts one finished request.
    pub fn request(&self, protocol: &str, route: &str, status: &str, seconds: f64) {
        if let Ok(mut m) = self.requests.lock() {
            *m.entry((protocol.into(), route.into(), status.into()))
                .or_default() += 1;
        }
        self.request_seconds.observe(seconds);
    }

    /// Counts cache lookups of one job (the change of a registrar's (hits, misses)).
    pub fn cache_lookups(&self, cache: Cache, hits: u64, misses: u64) {
        let c = &self.cache_lookups[cache as usize];
        c[0].fetch_add(hits, Ordering::Relaxed);
        c[1].fetch_add(misses, Ordering::Relaxed);
    }

    /// Renders everything, with the current gauges.
    pub fn render(
        &self,
        queued: i64,
        running: i64,
        maps: i64,
        registrations: i64,
        workers: usize,
    ) -> String {
        let mut out = String::new();
        let c = |o: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}");
        };
        let g = |o: &mut String, name: &str, help: &str, v: i64| {
            let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
        };
        let _ = writeln!(out, "# HELP colabsfm_requests_total Finished requests.\n# TYPE colabsfm_requests_total counter");
        if let Ok(m) = self.requests.lock() {
            for ((p, r, s), v) in m.iter() {
                let _ = writeln!(
                    out,
                    "colabsfm_requests_total{{protocol=\"{p}\",route=\"{r}\",status=\"{s}\"}} {v}"
                );
            }
        }
        let _ = writeln!(out, "# HELP colabsfm_request_seconds Request latency.\n# TYPE colabsfm_request_seconds histogram");
        self.request_seconds
            .render(&mut out, "colabsfm_request_seconds", "");
        c(
            &mut out,
            "colabsfm_uploads_total",
            "Maps stored.",
            self.uploads.load(Ordering::Relaxed),
        );
        c(
            &mut out,
            "colabsfm_upload_bytes_total",
            "Bytes of stored uploads.",
            self.upload_bytes.load(Ordering::Relaxed),
        );
        c(
            &mut out,
            "colabsfm_uploads_rejected_total",
            "Uploads refused (invalid or over limits).",
            self.upload_rejected.load(Ordering::Relaxed),
        );
        c(
            &mut out,
            "colabsfm_quota_rejected_total",
            "Requests refused by a tenant quota (quota.*).",
            self.quota_rejected.load(Ordering::Relaxed),
        );
        let _ = writeln!(out, "# HELP colabsfm_registrations_total Registrations computed.\n# TYPE colabsfm_registrations_total counter");
        let _ = writeln!(
            out,
            "colabsfm_registrations_total{{accepted=\"true\"}} {}",
            self.registrations_accepted.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            out,
            "colabsfm_registrations_total{{accepted=\"false\"}} {}",
            self.registrations_rejected.load(Ordering::Relaxed)
        );
        let _ = writeln!(out, "# HELP colabsfm_registration_seconds Worker time per registration.\n# TYPE colabsfm_registration_seconds histogram");
        self.registration_seconds
            .render(&mut out, "colabsfm_registration_seconds", "");
        let _ = writeln!(out, "# HELP colabsfm_cache_lookups_total Lookups of the workers' per-cloud caches (a hit skips the encoder or the FPFH description of a cloud).\n# TYPE colabsfm_cache_lookups_total counter");
        for cache in Cache::ALL {
            let name = cache.as_str();
            for (i, result) in ["hit", "miss"].iter().enumerate() {
                let _ = writeln!(
                    out,
                    "colabsfm_cache_lookups_total{{cache=\"{name}\",result=\"{result}\"}} {}",
                    self.cache_lookups[cache as usize][i].load(Ordering::Relaxed)
                );
            }
        }
        c(
            &mut out,
            "colabsfm_jobs_failed_total",
            "Job attempts that failed.",
            self.jobs_failed.load(Ordering::Relaxed),
        );
        c(
            &mut out,
            "colabsfm_queue_full_total",
            "Requests refused because the queue was full.",
            self.queue_full.load(Ordering::Relaxed),
        );
        g(&mut out, "colabsfm_jobs_queued", "Jobs waiting.", queued);
        g(&mut out, "colabsfm_jobs_running", "Jobs running.", running);
        g(&mut out, "colabsfm_maps", "Stored maps.", maps);
        g(
            &mut out,
            "colabsfm_registrations",
            "Stored registrations.",
            registrations,
        );
        g(
            &mut out,
            "colabsfm_workers",
            "Worker threads.",
            workers as i64,
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_counters_and_histograms() {
        let m = Metrics::default();
        m.request("http", "/maps", "200", 0.02);
        m.registration_seconds.observe(3.0);
        let text = m.render(1, 2, 3, 4, 5);
        assert!(text.contains(
            "colabsfm_requests_total{protocol=\"http\",route=\"/maps\",status=\"200\"} 1"
        ));
        assert!(text.contains("colabsfm_request_seconds_bucket{le=\"0.025\"} 1"));
        assert!(text.contains("colabsfm_request_seconds_bucket{le=\"0.01\"} 0"));
        assert!(text.contains("colabsfm_registration_seconds_count 1"));
        assert!(text.contains("colabsfm_jobs_running 2"));
        m.cache_lookups(Cache::Fpfh, 3, 2);
        m.cache_lookups(Cache::Fpfh, 1, 0);
        let text = m.render(0, 0, 0, 0, 1);
        assert!(text.contains("colabsfm_cache_lookups_total{cache=\"fpfh\",result=\"hit\"} 4"));
        assert!(text.contains("colabsfm_cache_lookups_total{cache=\"fpfh\",result=\"miss\"} 2"));
        assert!(text.contains("colabsfm_cache_lookups_total{cache=\"encoder\",result=\"hit\"} 0"));
    }
}
