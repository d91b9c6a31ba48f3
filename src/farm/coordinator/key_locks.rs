//! One submission at a time per `Idempotency-Key`.
//!
//! Retries of one request that race each other must all get the one job
//! (201 for the first, 200 with it for the rest). Without a lock the loser
//! of the race reached the store's unique index before the winner reached
//! the scheduler, and could only answer 503.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use tokio::sync::OwnedMutexGuard;

type KeyMutex = Arc<tokio::sync::Mutex<()>>;

/// The keys with a submission in flight.
#[derive(Debug, Default)]
pub struct KeyLocks {
    held: Mutex<HashMap<String, KeyMutex>>,
}

/// Held while one submission with its key is checked, stored and queued.
/// Owned, so the task that stores and queues the job holds it to the end
/// even when the request that started it is dropped.
#[derive(Debug)]
pub struct KeyGuard {
    locks: Arc<KeyLocks>,
    key: String,
    mutex: KeyMutex,
    _held: OwnedMutexGuard<()>,
}

impl KeyLocks {
    fn map(&self) -> std::sync::MutexGuard<'_, HashMap<String, KeyMutex>> {
        // Only inserts and removes happen under it: nothing to tear.
        self.held.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Waits until no other submission holds `key`.
    pub async fn lock(self: &Arc<Self>, key: &str) -> KeyGuard {
        let mutex = {
            let mut held = self.map();
            // Entries left by submissions dropped while they waited (the
            // client hung up): nobody holds them any more.
            held.retain(|_, m| Arc::strong_count(m) > 1);
            held.entry(key.to_string()).or_default().clone()
        };
        let held = mutex.clone().lock_owned().await;
        KeyGuard {
            locks: self.clone(),
            key: key.to_string(),
            mutex,
            _held: held,
        }
    }

    /// Keys with an entry (for tests).
    pub fn len(&self) -> usize {
        self.map().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl Drop for KeyGuard {
    fn drop(&mut self) {
        let mut held = self.locks.map();
        // The map's reference, this guard's and its lock's: nobody waits.
        if Arc::strong_count(&self.mutex) <= 3 {
            held.remove(&self.key);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn one_holder_per_key_and_nothing_left_behind() {
        let locks = Arc::new(KeyLocks::default());
        let a = locks.lock("k").await;
        let other = locks.lock("other").await;
        let waiting = {
            let locks = locks.clone();
            tokio::spawn(async move {
                let _b = locks.lock("k").await;
            })
        };
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        assert!(!waiting.is_finished(), "the second holder of k waits");
        drop(other);
        drop(a);
        waiting.await.expect("joined");
        assert!(locks.is_empty(), "{locks:?}");
    }
}
