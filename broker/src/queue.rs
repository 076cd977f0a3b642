//! The byte-bounded chunk queue between ingest and the learner.
//!
//! `push` waits while the queue holds more than its byte bound (backpressure reaches the
//! actors through HTTP/2 flow control, memory stays bounded). `pop` drops chunks whose
//! policy is more than `max_policy_lag` versions behind the latest and counts them.
use gallop_proto::pb::TrajectoryChunk;
use std::collections::VecDeque;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use tokio::sync::Notify;

/// Shared queue state; cheap to share behind an `Arc`.
pub struct Queue {
    inner: Mutex<VecDeque<(TrajectoryChunk, u64)>>,
    bytes: AtomicU64,
    max_bytes: u64,
    max_lag: u64,
    /// Chunks dropped for policy lag.
    pub stale: AtomicU64,
    changed: Notify,
}

impl Queue {
    /// A queue bounded at `max_bytes` with the lag cap `max_lag`.
    pub fn new(max_bytes: u64, max_lag: u64) -> Self {
        Self {
            inner: Mutex::new(VecDeque::new()),
            bytes: AtomicU64::new(0),
            max_bytes,
            max_lag,
            stale: AtomicU64::new(0),
            changed: Notify::new(),
        }
    }

    /// Bytes queued.
    pub fn bytes(&self) -> u64 {
        self.bytes.load(Ordering::Relaxed)
    }

    /// Chunks queued.
    pub fn len(&self) -> usize {
        self.inner.lock().unwrap().len()
    }

    /// Whether no chunk is queued.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Enqueues a validated chunk of `size` bytes, waiting while the queue is full.
    pub async fn push(&self, chunk: TrajectoryChunk, size: u64) {
        loop {
            let notified = self.changed.notified();
            {
                let mut q = self.inner.lock().unwrap();
                // One chunk always fits, so a chunk larger than the bound cannot deadlock.
                if q.is_empty() || self.bytes() + size <= self.max_bytes {
                    q.push_back((chunk, size));
                    self.bytes.fetch_add(size, Ordering::Relaxed);
                    drop(q);
                    self.changed.notify_waiters();
                    return;
                }
            }
            notified.await;
        }
    }

    /// Takes the oldest chunk whose policy version is at least `min_version` and within the
    /// lag cap of `latest`, waiting until one arrives.
    pub async fn pop(&self, latest: impl Fn() -> u64, min_version: u64) -> TrajectoryChunk {
        loop {
            let notified = self.changed.notified();
            {
                let mut q = self.inner.lock().unwrap();
                let floor = latest().saturating_sub(self.max_lag).max(min_version);
                let mut dropped = false;
                while let Some((c, size)) = q.pop_front() {
                    self.bytes.fetch_sub(size, Ordering::Relaxed);
                    if c.policy_version >= floor {
                        drop(q);
                        self.changed.notify_waiters();
                        return c;
                    }
                    self.stale.fetch_add(1, Ordering::Relaxed);
                    dropped = true;
                }
                drop(q);
                // Wake pushers waiting for room, but only if room was made: notifying here
                // unconditionally would wake this very loop and spin.
                if dropped {
                    self.changed.notify_waiters();
                }
            }
            notified.await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::time::Duration;

    fn chunk(v: u64) -> TrajectoryChunk {
        TrajectoryChunk { policy_version: v, ..Default::default() }
    }

    #[tokio::test]
    async fn backpressure_and_lag() {
        let q = Arc::new(Queue::new(100, 2));
        q.push(chunk(1), 60).await;
        let q2 = q.clone();
        let blocked = tokio::spawn(async move { q2.push(chunk(5), 60).await });
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(!blocked.is_finished(), "second push must wait for room");
        assert_eq!(q.bytes(), 60);
        // latest = 5: version 1 is beyond the lag cap (5 - 2 = 3) and is dropped.
        let c = q.pop(|| 5, 0).await;
        assert_eq!(c.policy_version, 5);
        blocked.await.unwrap();
        assert_eq!(q.stale.load(Ordering::Relaxed), 1);
        assert_eq!(q.bytes(), 0);
    }
}
