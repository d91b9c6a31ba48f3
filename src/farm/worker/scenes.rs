//! Built scenes by content hash: fetched from the coordinator once, built
//! once, and kept (least recently used first out) for the units that follow.

use super::http::{ReadError, answers, authed, read_limited, seg, url};
use super::*;

/// Built scenes kept per worker.
pub(super) const SCENE_CACHE: usize = 8;

/// Scene text (the canonical JSON fetched, in bytes) of the built scenes
/// kept per worker. The text is the measure of a built scene's memory (no
/// closer one is kept): its primitives and BVH take a few times the text
/// of their lines, so eight scenes near the 1 GiB a reply may have held
/// gigabytes. One scene over it alone is still kept, for its next units.
pub(super) const SCENE_CACHE_BYTES: usize = 256 << 20;

/// Most bytes of a scene read from the coordinator (its canonical JSON):
/// far past any scene a worker could build and hold, short of a reply that
/// never ends.
pub(super) const MAX_SCENE_REPLY: usize = 1 << 30;

/// Fetches of a scene in a row that may fail for a reason that is not the
/// scene's (the network, a busy coordinator, a proxy) before the units
/// waiting on it are reported failed: a scene this worker can never get
/// (too big for its link in the fetch's time, a proxy that always refuses
/// it) would otherwise have its units given back and leased to it again,
/// round after round, with no failure ever counted and the job stuck.
pub(super) const MAX_SCENE_FETCHES: u32 = 5;

/// How long a scene reply may go without a byte (its whole transfer may
/// take as long as its size needs).
pub(super) const SCENE_IDLE: Duration = Duration::from_secs(60);

/// Why a scene could not be had: `transient` when fetching it failed (the
/// network, the coordinator busy), which says nothing about the job.
#[derive(Debug, Clone)]
pub(super) struct SceneError {
    pub(super) transient: bool,
    pub(super) message: String,
}

impl std::fmt::Display for SceneError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

/// A scene being fetched and built (`None`), or the outcome.
pub(super) type SceneCell = watch::Receiver<Option<Result<Arc<Scene>, SceneError>>>;

/// Built scenes (and fetches in flight) by content hash. The least recently
/// used goes first once more than [`SCENE_CACHE`] are held or their text
/// passes [`SCENE_CACHE_BYTES`]: by insertion order, a long job's scene, used
/// by nearly every unit, was evicted by a few small jobs' and fetched and
/// built again.
#[derive(Default)]
pub(super) struct SceneCache {
    /// Each scene's cell, and its text's length in bytes (0 until built).
    pub(super) map: HashMap<String, (SceneCell, usize)>,
    /// The hashes of `map`, least recently used first.
    pub(super) order: VecDeque<String>,
    /// The sum of `map`'s lengths.
    pub(super) bytes: usize,
}

impl SceneCache {
    /// The cell of `hash`, which becomes the most recently used; `None`
    /// for a fetch that died (see [`lost`]), which is dropped: it was
    /// never evicted, and every unit of its scene failed on it.
    pub(super) fn get(&mut self, hash: &str) -> Option<SceneCell> {
        let (cell, len) = self.map.get(hash)?;
        let cell = cell.clone();
        // (Built, it is no fetch: its answer is on its way.)
        if *len == 0 && lost(&cell) {
            self.remove(hash);
            return None;
        }
        self.order.retain(|h| h != hash);
        self.order.push_back(hash.to_string());
        Some(cell)
    }

    /// Adds `hash` (not held), the most recently used.
    pub(super) fn insert(&mut self, hash: &str, cell: SceneCell) {
        if let Some((_, old)) = self.map.insert(hash.to_string(), (cell, 0)) {
            self.bytes = self.bytes.saturating_sub(old);
            self.order.retain(|h| h != hash);
        }
        self.order.push_back(hash.to_string());
        self.evict(hash);
    }

    /// Records the text length of `hash`'s built scene, if `cell` is still
    /// its entry (it may have been evicted and fetched anew meanwhile).
    pub(super) fn built(&mut self, hash: &str, cell: &SceneCell, len: usize) {
        if let Some(e) = self.map.get_mut(hash)
            && e.0.same_channel(cell)
        {
            self.bytes = self.bytes.saturating_sub(e.1).saturating_add(len);
            e.1 = len;
        }
        self.evict(hash);
    }

    /// Drops `hash` if `cell` is still its entry: its fetch failed, which
    /// may be transient.
    pub(super) fn forget(&mut self, hash: &str, cell: &SceneCell) {
        if self.map.get(hash).is_some_and(|e| e.0.same_channel(cell)) {
            self.remove(hash);
        }
    }

    pub(super) fn remove(&mut self, hash: &str) {
        if let Some((_, len)) = self.map.remove(hash) {
            self.bytes = self.bytes.saturating_sub(len);
        }
        self.order.retain(|h| h != hash);
    }

    /// Evicts the least recently used built scenes, never `keep` (the one
    /// just added or built) and never a fetch in flight, until both limits
    /// hold or nothing else may go. An evicted fetch was not cached when
    /// it landed, and the next unit of its scene fetched and built it
    /// again beside it (a worker holding units of more than
    /// [`SCENE_CACHE`] scenes at once); fetches in flight are as many as
    /// the scenes of the units held, and take no bytes until built.
    pub(super) fn evict(&mut self, keep: &str) {
        while self.order.len() > SCENE_CACHE || self.bytes > SCENE_CACHE_BYTES {
            // (A scene's text is never empty: 0 is a fetch in flight.)
            let built =
                |h: &String| h != keep && self.map.get(h).is_some_and(|e| e.1 > 0 || lost(&e.0));
            let Some(old) = self.order.iter().find(|h| built(h)).cloned() else {
                break;
            };
            self.remove(&old);
        }
    }
}

/// Whether `cell`'s fetch ended without an answer: its task is gone (it
/// panicked) and the cell still empty.
fn lost(cell: &SceneCell) -> bool {
    cell.borrow().is_none() && cell.has_changed().is_err()
}

/// The built scene for `hash`, fetched and built at most once at a time.
/// The fetch is a task of its own: the units that wait on it may be
/// dropped (cancelled, given back) while others of the same scene are yet
/// to come, and they would start it again.
pub(super) async fn scene_for(w: &Arc<Inner>, hash: &str) -> Result<Arc<Scene>, SceneError> {
    let mut cell = {
        let mut cache = w.scenes.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(c) = cache.get(hash) {
            c
        } else {
            let (tx, rx) = watch::channel(None);
            cache.insert(hash, rx.clone());
            let (w, hash, mine) = (w.clone(), hash.to_string(), rx.clone());
            tokio::spawn(async move {
                // Not past the worker's end: it holds the worker's threads.
                let mut stop = w.stop.clone();
                let failed = w.failed_fetches(&hash);
                let fetch = async {
                    // After failures, a pause: the units are given back,
                    // and come straight back to this worker.
                    if failed > 0 {
                        let pause = Duration::from_millis(100 << failed.min(7));
                        tokio::time::sleep(pause).await;
                    }
                    fetch_and_build(&w, hash.clone()).await
                };
                let mut len = 0;
                let r = tokio::select! {
                    r = fetch => {
                        let r = r.map(|(scene, n)| {
                            len = n;
                            scene
                        });
                        w.note_scene_fetch(&hash, r)
                    }
                    _ = stopped(&mut stop) => Err(SceneError {
                        transient: true,
                        message: "the worker is stopping".into(),
                    }),
                };
                {
                    let mut cache = w.scenes.lock().unwrap_or_else(|p| p.into_inner());
                    match &r {
                        Ok(_) => cache.built(&hash, &mine, len),
                        // Not cached: the failure may be transient.
                        Err(_) => cache.forget(&hash, &mine),
                    }
                }
                tx.send_replace(Some(r));
            });
            rx
        }
    };
    match cell.wait_for(Option::is_some).await {
        Ok(r) => r.clone().unwrap_or_else(|| Err(fetch_lost())),
        Err(_) => Err(fetch_lost()),
    }
}

/// The fetch task ended without an answer (it panicked, or the runtime is
/// shutting down).
pub(super) fn fetch_lost() -> SceneError {
    SceneError {
        transient: true,
        message: "the scene fetch ended without an answer".into(),
    }
}

/// Fetches the scene, retrying quick transient failures (a refused or
/// reset connection, a 5xx) three times over about 1.5 s, then builds it
/// (errors there are the scene's own); the built scene and its text's
/// length in bytes. A timeout is not retried: one 60 s
/// attempt is already two default leases, and a coordinator that slow is
/// better served by the units going back (the leases waiting on the fetch
/// are kept alive by their heartbeats meanwhile).
pub(super) async fn fetch_and_build(
    w: &Inner,
    hash: String,
) -> Result<(Arc<Scene>, usize), SceneError> {
    let transient = |message: String| SceneError {
        transient: true,
        message,
    };
    let lasting = |message: String| SceneError {
        transient: false,
        message,
    };
    let path = format!("/v1/worker/scenes/{}", seg(&hash));
    let mut delay = Duration::from_millis(100);
    let mut attempt = 0;
    let bytes = loop {
        attempt += 1;
        // The answer's head within a minute, then its bytes at any pace
        // that does not stall for one: a big scene on a slow link takes
        // what its size takes.
        let req = authed(w.http.get(url(&w.cfg.coordinator, &path)), &w.cfg.token).send();
        let r = match tokio::time::timeout(SCENE_IDLE, req).await {
            Ok(r) => r,
            Err(_) => {
                let e = ReadError::Idle(SCENE_IDLE);
                return Err(transient(format!("fetching scene: {e}")));
            }
        };
        let err = match r {
            Ok(r) if r.status().is_success() => {
                match read_limited(r, MAX_SCENE_REPLY, SCENE_IDLE).await {
                    Ok(b) => break b,
                    Err(e @ ReadError::TooLong(_)) => {
                        return Err(lasting(format!("fetching scene: {e}")));
                    }
                    Err(e @ ReadError::Idle(_)) => {
                        return Err(transient(format!("fetching scene: {e}")));
                    }
                    Err(ReadError::Http(e)) => transient(format!(
                        "fetching scene: {}",
                        crate::farm::client::http_message(&e)
                    )),
                }
            }
            // Only the coordinator's own word that it has no such scene
            // is the job's problem: a proxy's 404 while it restarts, a 408,
            // a 429 or a 5xx say nothing about the scene.
            Ok(r) => {
                let status = r.status();
                if status == StatusCode::NOT_FOUND
                    && tokio::time::timeout(SCENE_IDLE, answers(r, "not_found"))
                        .await
                        .unwrap_or(false)
                {
                    return Err(lasting(
                        "fetching scene: the coordinator has no such scene".into(),
                    ));
                }
                transient(format!("fetching scene: HTTP {status}"))
            }
            // With the fix for a certificate or protocol mismatch, as at
            // registration: the coordinator may have changed its certificate.
            Err(e) => transient(format!(
                "fetching scene: {}",
                crate::farm::client::http_message(&e)
            )),
        };
        if attempt >= 4 {
            return Err(err);
        }
        tracing::debug!(error = %err, attempt, "scene fetch failed; retrying");
        tokio::time::sleep(delay).await;
        delay *= 2;
    };
    tokio::task::spawn_blocking(move || {
        // Transient: bytes that are not the scene came from something in
        // the way (a proxy's or captive portal's page during a restart),
        // not from the scene, and count towards `MAX_SCENE_FETCHES` like
        // any fetch that failed; failed at once, three such blips failed
        // the job.
        if scene_io::hash_bytes(&bytes) != hash {
            return Err(transient(
                "fetching scene: the bytes do not match its hash".into(),
            ));
        }
        // Bounded and validated as the coordinator reads a submission: a
        // coordinator's bug or a forged reply is no more trusted than that.
        let desc =
            scene_io::parse_canonical(&bytes, MAX_SCENE_REPLY).map_err(|p| lasting(p.message))?;
        let scene = scene_io::build_scene(&desc).map_err(|p| lasting(p.message))?;
        Ok((Arc::new(scene), bytes.len()))
    })
    .await
    .map_err(|e| lasting(e.to_string()))?
}
