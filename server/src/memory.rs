//! Giving freed heap memory back to the operating system.
//!
//! An upload holds its body and parsed cloud (about 270 MB at 2 M points) and a registration
//! its prepared clouds and network tensors; when they are dropped, glibc's allocator keeps the
//! freed pages in its arenas for reuse. After a burst of work the process's resident set stays
//! at its peak while idle. [`spawn_trimmer`] asks the allocator to return free pages every
//! `limits.memory_trim_s` seconds when something was freed since the last time
//! (`benchmarks/idle_rss.sh` measures the resident set with and without it).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Set by work that freed large buffers; cleared by each trim.
static FREED: AtomicBool = AtomicBool::new(false);

/// Records that large buffers were freed (an upload, a job): the next tick trims.
pub fn note_freed() {
    FREED.store(true, Ordering::Relaxed);
}

/// Returns free heap pages of every arena to the operating system (glibc `malloc_trim`);
/// whether the allocator released any. A no-op elsewhere.
pub fn trim() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: malloc_trim only walks the allocator's own free lists under its locks.
        unsafe { libc::malloc_trim(0) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Every `every` (none when zero), trims on a blocking thread if [`note_freed`] was called
/// since the last tick, until shutdown.
pub fn spawn_trimmer(app: &crate::app::App, every: Duration) {
    if every.is_zero() {
        return;
    }
    let app = app.clone();
    tokio::spawn(async move {
        loop {
            tokio::select! {
                _ = tokio::time::sleep(every) => {}
                _ = app.shutdown_started() => break,
            }
            if FREED.swap(false, Ordering::Relaxed) {
                let released = tokio::task::spawn_blocking(trim).await.unwrap_or(false);
                tracing::debug!(released, "trimmed the heap");
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Freed large blocks below the heap top go back to the system: the resident set after a
    /// trim is below what it was with the blocks freed but kept.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn trim_returns_freed_heap_pages() {
        fn rss_kib() -> u64 {
            std::fs::read_to_string("/proc/self/status")
                .ok()
                .and_then(|s| {
                    s.lines()
                        .find(|l| l.starts_with("VmRSS:"))
                        .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
                })
                .unwrap_or(0)
        }
        // Many blocks below the mmap threshold (128 KiB), so they live in the heap; one kept
        // at the end pins the top, so only a trim of the middle gives the pages back.
        let mut blocks: Vec<Vec<u8>> = (0..4000).map(|i| vec![i as u8; 100_000]).collect();
        let pin = vec![1u8; 100_000];
        blocks.iter_mut().for_each(|b| b[0] = 1);
        drop(blocks);
        let kept = rss_kib();
        assert!(trim() || rss_kib() < kept);
        let trimmed = rss_kib();
        assert!(
            trimmed + 200_000 < kept,
            "resident set {kept} KiB before the trim, {trimmed} KiB after"
        );
        drop(pin);
    }
}
