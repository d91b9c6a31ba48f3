//! The coordinator's durable state in embedded SQLite (`<data>/farm.sqlite3`).
//!
//! What is stored: accepted jobs, their scenes, each completed unit's encoded
//! [`crate::render::TileBuffer`] while the job runs, now and then folded
//! into the job's partial film (`partials`, see
//! [`crate::farm::coordinator::fold`]), and the final film once it ends
//! (the unit rows and the partial are then dropped). A film longer than
//! SQLite's largest value (a billion bytes: an 8192x8192 frame is 1.3 GB
//! encoded) is stored in parts, the first in its row and the rest in
//! `blob_parts`. Workers' registrations and departures are stored too
//! (names, slots: up to `REMEMBERED_WORKERS`). Scheduling state (leases,
//! queues) is memory only: it is rebuilt from this on restart.
//!
//! All writes go through one writer thread that gathers whatever batches are
//! waiting into one transaction (group commit): callers await the commit, so
//! an acknowledgement always follows durability, while the writing itself
//! stays off the async runtime and off the scheduler lock.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::thread::JoinHandle;

use rusqlite::{Connection, OptionalExtension, params};
use tokio::sync::oneshot;

use crate::farm::coordinator::lease_id::LeaseKey;
use crate::farm::metrics::{FAST_BUCKETS, Histogram};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("sqlite: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    #[error("the store is closed")]
    Closed,
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
    /// A write the writer thread could not commit (a full disk, a failed
    /// fsync): the data on disk is as it was before.
    #[error("could not write to the store: {0}")]
    Write(String),
    #[error(
        "data folder {0} is in use by another coordinator (two schedulers on one \
         database would lease the same units); stop it or pick another --data"
    )]
    InUse(String),
    #[error("data folder {path}: {source}")]
    Folder {
        path: String,
        source: std::io::Error,
    },
}

/// A job's durable row.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRow {
    pub id: String,
    pub seq: u64,
    pub name: String,
    pub priority: i32,
    pub scene_hash: String,
    /// `RenderSettings` as JSON.
    pub settings_json: String,
    pub state: String,
    pub created_ms: u64,
    pub started_ms: Option<u64>,
    pub finished_ms: Option<u64>,
    pub error: Option<String>,
    pub idempotency_key: Option<String>,
    pub request_hash: Option<String>,
    /// The job's end summary as JSON ([`EndSummary`]) once it has ended,
    /// in the column `non_finite`, named for what it first held.
    ///
    /// [`EndSummary`]: crate::farm::coordinator::scheduler::EndSummary
    pub end_summary_json: Option<String>,
}

/// One write; a batch of them commits atomically.
#[derive(Debug)]
pub enum Op {
    Scene {
        hash: String,
        json: Arc<Vec<u8>>,
    },
    Job(Box<JobRow>),
    Started {
        id: String,
        started_ms: u64,
    },
    Unit {
        job_id: String,
        unit: u32,
        data: Vec<u8>,
        /// Who rendered it, for the job's `workers` after a restart.
        worker_id: Option<String>,
    },
    /// A worker registered: its id keeps working after a restart (it is
    /// made under the lease key), and this keeps its name and slots too.
    Worker {
        id: String,
        name: String,
        slots: u32,
        registered_ms: u64,
    },
    /// A worker said it stopped (or was told to, by hand): its id stays
    /// retired after a restart.
    WorkerLeft {
        id: String,
        left_ms: u64,
    },
    /// Job `job_id`'s unit rows `consumed` were folded into `partial`,
    /// which replaces the job's partial and those rows (nothing, once the
    /// job has ended).
    Fold {
        job_id: String,
        partial: StoredPartial,
        consumed: Vec<u32>,
    },
    /// The job ended: its state, and its film replacing its unit rows.
    Finish {
        id: String,
        state: String,
        finished_ms: u64,
        error: Option<String>,
        /// As [`JobRow::end_summary_json`].
        end_summary_json: String,
        film: Option<Vec<u8>>,
    },
    /// Ended jobs past their keeping time ([`CoordinatorConfig::keep_finished`]):
    /// their rows, films and parts, and every scene no job left names.
    /// A job queued or running on disk is left alone (one of a state this
    /// version does not know was restored as failed, and goes too).
    ///
    /// [`CoordinatorConfig::keep_finished`]: crate::farm::coordinator::CoordinatorConfig::keep_finished
    Forget {
        ids: Vec<String>,
    },
    /// Tests only: from this commit on, the writer refuses as a full disk
    /// would (`SQLITE_FULL`) any commit that grows the database past its
    /// pages now plus `Some(spare)` pages (SQLite's `max_page_count`, a
    /// setting of the writer's connection); `None` lifts the cap.
    #[cfg(test)]
    CapPages(Option<u32>),
}

/// A job as loaded at startup; its completed units are read one at a time
/// with [`Store::for_each_unit`].
#[derive(Debug)]
pub struct LoadedJob {
    pub row: JobRow,
    /// Present for jobs that had not ended; one copy per scene, shared by
    /// the jobs of that scene.
    pub scene_json: Option<std::sync::Arc<Vec<u8>>>,
    /// Bytes of an ended job's film, its parts included.
    pub film_bytes: u64,
}

/// A running job's partial film as stored: the sums of the units it
/// covers (a whole-frame `TileBuffer` encoding), which units those are (a
/// bit per unit, unit `u` at bit `u % 8` of byte `u / 8`), and what the
/// job's view needs of them (JSON). Made and read by
/// [`crate::farm::coordinator::fold`].
#[derive(Debug, Clone, PartialEq)]
pub struct StoredPartial {
    pub film: Vec<u8>,
    pub done: Vec<u8>,
    pub summary: String,
}

type Reply = oneshot::Sender<Result<(), String>>;
type Batch = (Vec<Op>, Reply);

pub struct Store {
    /// How long durable commits take, as callers of [`Store::write`] wait.
    pub db_write: Histogram,
    tx: Mutex<Option<mpsc::Sender<Batch>>>,
    writer: Mutex<Option<JoinHandle<()>>>,
    /// Dropping the sender stops the checkpointer.
    checkpointer: Mutex<Option<(mpsc::Sender<()>, JoinHandle<()>)>>,
    read: Mutex<Connection>,
    /// The database file and how it was opened, for [`Store::read_apart`].
    path: PathBuf,
    durability: Durability,
    lease_key: LeaseKey,
    /// An exclusive advisory lock on `farm.lock`, held until [`Store::close`]
    /// (the OS releases it when the process dies, even by SIGKILL).
    lock: Mutex<Option<std::fs::File>>,
    /// Whether the last commit the writer tried was refused for a full disk.
    disk_full: Arc<AtomicBool>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Store")
    }
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS scenes(hash TEXT PRIMARY KEY, json BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS jobs(
  id TEXT PRIMARY KEY,
  seq INTEGER NOT NULL UNIQUE,
  name TEXT NOT NULL,
  priority INTEGER NOT NULL,
  scene_hash TEXT NOT NULL,
  settings TEXT NOT NULL,
  state TEXT NOT NULL,
  created_ms INTEGER NOT NULL,
  started_ms INTEGER,
  finished_ms INTEGER,
  error TEXT,
  idem_key TEXT UNIQUE,
  request_hash TEXT,
  non_finite TEXT
);
CREATE TABLE IF NOT EXISTS units(
  job_id TEXT NOT NULL,
  unit INTEGER NOT NULL,
  data BLOB NOT NULL,
  worker_id TEXT,
  PRIMARY KEY(job_id, unit)
);
-- For forgetting a scene once no job names it.
CREATE INDEX IF NOT EXISTS jobs_scene ON jobs(scene_hash);
CREATE TABLE IF NOT EXISTS films(job_id TEXT PRIMARY KEY, data BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS partials(
  job_id TEXT PRIMARY KEY,
  film BLOB NOT NULL,
  done BLOB NOT NULL,
  summary TEXT NOT NULL
);
-- The parts after the first of a film (blob 'film', of `films`) or a
-- partial's film (blob 'partial', of `partials`) too long for one value.
CREATE TABLE IF NOT EXISTS blob_parts(
  job_id TEXT NOT NULL,
  blob TEXT NOT NULL,
  part INTEGER NOT NULL,
  data BLOB NOT NULL,
  PRIMARY KEY(job_id, blob, part)
);
CREATE TABLE IF NOT EXISTS meta(key TEXT PRIMARY KEY, value BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS workers(
  id TEXT PRIMARY KEY,
  name TEXT NOT NULL,
  slots INTEGER NOT NULL,
  registered_ms INTEGER NOT NULL,
  left_ms INTEGER
);
";

/// A worker's row ([`Store::load_workers`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredWorker {
    pub id: String,
    pub name: String,
    pub slots: u32,
    /// It said it stopped: its id is retired.
    pub left: bool,
}

/// Registrations kept across restarts (a worker process registers once,
/// so this bounds the table, not the farm).
pub const REMEMBERED_WORKERS: usize = 10_000;

/// The data folder's lease key: made once, kept in `meta`, so lease ids
/// issued before a restart still verify after it.
fn lease_key(c: &Connection) -> Result<LeaseKey, StoreError> {
    let old: Option<Vec<u8>> = c
        .query_row("SELECT value FROM meta WHERE key = 'lease_key'", [], |r| {
            r.get(0)
        })
        .optional()?;
    if let Some(v) = old {
        return LeaseKey::try_from(v.as_slice())
            .map_err(|_| StoreError::Corrupt(format!("lease key of {} bytes", v.len())));
    }
    let mut key = [0u8; 32];
    getrandom::fill(&mut key).map_err(|e| StoreError::Io(std::io::Error::other(e.to_string())))?;
    c.execute(
        "INSERT INTO meta(key, value) VALUES('lease_key', ?1)",
        [&key[..]],
    )?;
    Ok(key)
}

/// The unit layout of data folders that record none: every version before
/// layouts were recorded cut jobs this way (the coordinator's
/// `Layout::fingerprint` then, renderer `0.1.0+src.fd167a388f2829a9`).
/// Fixed for good: it names what those folders hold.
pub const UNRECORDED_LAYOUT: &str = "e889da758d6721b4";

/// What a data folder's `meta` records as the origin of its unit rows:
/// the renderer id, and the unit layout after it unless that is
/// [`UNRECORDED_LAYOUT`]. One value, so a version from before layouts were
/// recorded, which compares the renderer id alone, sees a folder written
/// under another layout as another renderer's and drops its units too
/// (kept, they would be read as other tiles and samples).
fn units_origin(renderer: &str, layout: &str) -> String {
    if layout == UNRECORDED_LAYOUT {
        renderer.to_string()
    } else {
        format!("{renderer} layout {layout}")
    }
}

/// Ties the data folder to `renderer` ([`crate::render::version`]) and to
/// `layout`, the digest of how unit numbers map to a tile and a sample
/// range (the coordinator's `Layout::fingerprint`), recorded as
/// [`units_origin`]. Under another origin, or none recorded (a folder from
/// before renderer ids), the completed units of unfinished jobs are
/// dropped, to be rendered again (merged with another renderer's samples
/// they would make an image that neither renderer gives; read under
/// another layout they would be other tiles and samples), and the lease
/// key is replaced, so results of leases the old farm issued find no unit.
/// Finished jobs keep their films: each was assembled from one renderer's
/// samples. Runs before the lease key is read.
fn adopt_renderer(c: &mut Connection, renderer: &str, layout: &str) -> Result<(), StoreError> {
    let origin = units_origin(renderer, layout);
    let old: Option<Vec<u8>> = c
        .query_row("SELECT value FROM meta WHERE key = 'renderer'", [], |r| {
            r.get(0)
        })
        .optional()?;
    if old.as_deref() == Some(origin.as_bytes()) {
        return Ok(());
    }
    let tx = c.transaction()?;
    let dropped = tx.execute(
        "DELETE FROM units WHERE job_id IN
           (SELECT id FROM jobs WHERE state NOT IN ('completed', 'failed', 'canceled'))",
        [],
    )?;
    // Folded units are completed units too.
    tx.execute_batch(
        "DELETE FROM partials WHERE job_id IN
           (SELECT id FROM jobs WHERE state NOT IN ('completed', 'failed', 'canceled'));
         DELETE FROM blob_parts WHERE blob = 'partial' AND job_id IN
           (SELECT id FROM jobs WHERE state NOT IN ('completed', 'failed', 'canceled'));",
    )?;
    tx.execute("DELETE FROM meta WHERE key = 'lease_key'", [])?;
    // Their ids were made under the key that goes.
    tx.execute("DELETE FROM workers", [])?;
    tx.execute(
        "INSERT OR REPLACE INTO meta(key, value) VALUES('renderer', ?1)",
        [origin.as_bytes()],
    )?;
    tx.commit()?;
    if let Some(old) = old {
        tracing::warn!(
            previous = %String::from_utf8_lossy(&old),
            now = %origin,
            dropped_units = dropped,
            "the data folder was written by another renderer or unit layout: completed \
             units of unfinished jobs will be rendered again, and its leases are void"
        );
    } else if dropped > 0 {
        tracing::warn!(
            now = %origin,
            dropped_units = dropped,
            "the data folder names no renderer: completed units of unfinished \
             jobs will be rendered again"
        );
    }
    Ok(())
}

/// WAL bytes past which the writer checkpoints it itself (64 MiB), at
/// most: see [`wal_limit`].
const WAL_LIMIT_BYTES: i64 = 64 << 20;

/// The WAL bytes past which the writer rewinds the WAL, for a data folder
/// whose volume has `room` bytes free: [`WAL_LIMIT_BYTES`], or a quarter
/// of the room where that is less. On a volume with less room than the
/// bound the WAL took all of it, and then no checkpoint could grow the
/// database to copy it in: every write failed until the volume grew.
fn wal_limit_for_room(room: u64) -> i64 {
    WAL_LIMIT_BYTES.min(i64::try_from(room / 4).unwrap_or(i64::MAX))
}

/// The size of the WAL file in `dir` (0 when there is none).
fn wal_bytes(dir: &Path) -> i64 {
    std::fs::metadata(dir.join("farm.sqlite3-wal")).map_or(0, |m| m.len() as i64)
}

/// [`wal_limit_for_room`] for the volume `dir` is on (the bound itself
/// when the volume cannot be asked).
fn wal_limit(dir: &Path) -> i64 {
    wal_limit_for_room(room_in(dir))
}

/// Bytes free to this process on the volume `dir` is on (`u64::MAX` when
/// the volume cannot be asked).
fn room_in(dir: &Path) -> u64 {
    rustix::fs::statvfs(dir).map_or(u64::MAX, |s| s.f_bavail.saturating_mul(s.f_frsize))
}

/// Copies the WAL into the database without waiting for anyone, beside the
/// writer; returns the frames the WAL holds.
fn checkpoint(c: &Connection) -> Result<i64, rusqlite::Error> {
    c.query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |r| r.get(1))
}

/// The writer's checkpoint, between two commits, once the WAL the
/// checkpointer last saw passes `limit` bytes. SQLite reuses a WAL from its
/// start only once a checkpoint has copied all of it, and while results
/// keep coming the checkpointer's never does (new frames land while it
/// copies): a 1024x1024 job at 64 passes grew the WAL to 1.3 GB. With no
/// commit in flight this one copies the rest (the frames since the
/// checkpointer's last pass), so the next commit starts the WAL over, and
/// `journal_size_limit` cuts the file back. A `TRUNCATE` checkpoint from the
/// checkpointer did the same but held the writer through the WAL's
/// truncation and sync: the lease benchmark's p99 went from 3.5 to 41 ms.
fn rewind_wal(c: &Connection, frames: &AtomicI64, page: i64, limit: i64) {
    if frames.load(Ordering::Relaxed).saturating_mul(page) <= limit {
        return;
    }
    match checkpoint(c) {
        Ok(_) => frames.store(0, Ordering::Relaxed),
        Err(e) => tracing::warn!(error = %e, "WAL checkpoint failed"),
    }
}

/// What an acknowledged write survives. Either way a crash never corrupts
/// the database (WAL); the difference is the last commits before a crash
/// of the machine.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Durability {
    /// A killed coordinator process (SIGKILL, OOM): SQLite's WAL with
    /// `synchronous=NORMAL`, no fsync per commit. A power loss or kernel
    /// crash may lose the last commits, which are then rendered again.
    #[default]
    Process,
    /// A power loss or kernel crash too: `synchronous=FULL`, an fsync per
    /// commit (one per group-committed batch, not one per result).
    Power,
}

/// An I/O error about `path` in the data folder, naming the path.
fn folder_error(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Folder {
        path: path.display().to_string(),
        source,
    }
}

/// One coordinator per data folder: the scheduler's state is in memory, so
/// a second process on the same database would resume the same jobs and
/// lease their units again. An advisory lock (`flock`), so it needs a local
/// file system (NFS may not honour it).
fn lock_folder(dir: &Path) -> Result<std::fs::File, StoreError> {
    let path = dir.join("farm.lock");
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(folder_error(&path))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(StoreError::InUse(dir.display().to_string())),
        Err(std::fs::TryLockError::Error(source)) => Err(folder_error(&path)(source)),
    }
}

fn open_conn(path: &Path, durability: Durability) -> Result<Connection, StoreError> {
    let conn = Connection::open(path)?;
    conn.pragma_update(None, "journal_mode", "WAL")?;
    let (sync, level) = match durability {
        Durability::Process => ("NORMAL", 1),
        Durability::Power => ("FULL", 2),
    };
    conn.pragma_update(None, "synchronous", sync)?;
    // SQLite ignores a setting it cannot apply; a promise of durability
    // must not rest on that.
    let got: i64 = conn.query_row("PRAGMA synchronous", [], |r| r.get(0))?;
    if got != level {
        return Err(StoreError::Corrupt(format!(
            "synchronous={sync} did not take (SQLite reports level {got})"
        )));
    }
    conn.busy_timeout(std::time::Duration::from_secs(5))?;
    Ok(conn)
}

/// The schema did not fit the database at `path`: another program's
/// SQLite file where `farm.sqlite3` should be. SQLite's own message quotes
/// the whole statement (the schema, many lines), so only its reason is
/// kept; other errors (a full disk, a damaged file) stay as they are.
fn not_ours(path: &Path, e: rusqlite::Error) -> StoreError {
    match e {
        rusqlite::Error::SqlInputError { msg, .. } => StoreError::Corrupt(format!(
            "{} is not a portalfarm database ({msg}): move it away or pick another --data",
            path.display()
        )),
        e => StoreError::Sqlite(e),
    }
}

/// Gives the units table of a data folder made before units recorded
/// their worker its `worker_id` column (empty in the old rows).
fn add_unit_workers(conn: &Connection) -> Result<(), rusqlite::Error> {
    add_column(conn, "units", "worker_id", "TEXT")
}

/// Gives the workers table of a data folder made before workers could
/// leave its `left_ms` column (empty: none left).
fn add_worker_left(conn: &Connection) -> Result<(), rusqlite::Error> {
    add_column(conn, "workers", "left_ms", "INTEGER")
}

/// Adds `column` to `table` unless it is there.
fn add_column(
    conn: &Connection,
    table: &str,
    column: &str,
    kind: &str,
) -> Result<(), rusqlite::Error> {
    let has = conn
        .prepare("SELECT 1 FROM pragma_table_info(?1) WHERE name = ?2")?
        .exists([table, column])?;
    if !has {
        conn.execute_batch(&format!("ALTER TABLE {table} ADD COLUMN {column} {kind}"))?;
    }
    Ok(())
}

impl Store {
    /// Opens (creating if needed) the database under `dir`, for a farm whose
    /// samples `renderer` computes, in units cut as `layout` says (see
    /// `adopt_renderer`).
    pub fn open(
        dir: &Path,
        renderer: &str,
        layout: &str,
        durability: Durability,
    ) -> Result<Store, StoreError> {
        // (create_dir_all on a file said "File exists", as if the folder did.)
        if dir.exists() && !dir.is_dir() {
            return Err(folder_error(dir)(std::io::Error::new(
                std::io::ErrorKind::NotADirectory,
                "not a folder",
            )));
        }
        std::fs::create_dir_all(dir).map_err(folder_error(dir))?;
        let lock = lock_folder(dir)?;
        let path = dir.join("farm.sqlite3");
        let mut wconn = open_conn(&path, durability)?;
        wconn
            .execute_batch(SCHEMA)
            .and_then(|()| add_unit_workers(&wconn))
            .and_then(|()| add_worker_left(&wconn))
            .map_err(|e| not_ours(&path, e))?;
        // Unit rows of ended jobs, left by versions that wrote a late
        // result after its job's end, and partials of jobs a version that
        // did not fold ended.
        wconn.execute_batch(
            "DELETE FROM units WHERE job_id IN
               (SELECT id FROM jobs WHERE state IN ('completed', 'failed', 'canceled'));
             DELETE FROM partials WHERE job_id IN
               (SELECT id FROM jobs WHERE state IN ('completed', 'failed', 'canceled'));
             DELETE FROM blob_parts WHERE blob = 'partial' AND job_id IN
               (SELECT id FROM jobs WHERE state IN ('completed', 'failed', 'canceled'));",
        )?;
        adopt_renderer(&mut wconn, renderer, layout)?;
        wconn.execute(
            "DELETE FROM workers WHERE id NOT IN
               (SELECT id FROM workers ORDER BY registered_ms DESC LIMIT ?1)",
            [REMEMBERED_WORKERS as i64],
        )?;
        let lease_key = lease_key(&wconn)?;
        let read = open_conn(&path, durability)?;
        let (tx, rx) = mpsc::channel::<Batch>();
        let folder = dir.to_path_buf();
        let disk_full = Arc::new(AtomicBool::new(false));
        let full = disk_full.clone();
        // A WAL checkpoint copies megabytes; done by the committing thread
        // it stalls every commit waiting behind it (tens of ms at p99), so
        // a thread of its own does it, passively, beside the writer.
        wconn.pragma_update(None, "wal_autocheckpoint", 0)?;
        wconn.pragma_update(None, "journal_size_limit", WAL_LIMIT_BYTES)?;
        let cconn = open_conn(&path, durability)?;
        let page: i64 = cconn.query_row("PRAGMA page_size", [], |r| r.get(0))?;
        let frames = Arc::new(AtomicI64::new(0));
        let seen = frames.clone();
        let (ctx, crx) = mpsc::channel::<()>();
        let checkpointer = std::thread::Builder::new()
            .name("farm-checkpoint".into())
            .spawn(move || {
                while let Err(mpsc::RecvTimeoutError::Timeout) =
                    crx.recv_timeout(std::time::Duration::from_millis(250))
                {
                    match checkpoint(&cconn) {
                        Ok(n) => seen.store(n, Ordering::Relaxed),
                        Err(e) => tracing::warn!(error = %e, "WAL checkpoint failed"),
                    }
                }
            })?;
        let writer = std::thread::Builder::new()
            .name("farm-store".into())
            .spawn(move || writer_loop(wconn, rx, &frames, page, &folder, &full))?;
        Ok(Store {
            db_write: Histogram::new(FAST_BUCKETS),
            tx: Mutex::new(Some(tx)),
            writer: Mutex::new(Some(writer)),
            checkpointer: Mutex::new(Some((ctx, checkpointer))),
            read: Mutex::new(read),
            path,
            durability,
            lease_key,
            lock: Mutex::new(Some(lock)),
            disk_full,
        })
    }

    /// The key that signs this data folder's lease ids.
    pub fn lease_key(&self) -> LeaseKey {
        self.lease_key
    }

    /// Bytes free on the data folder's volume (`u64::MAX` when it cannot
    /// be asked).
    pub fn room(&self) -> u64 {
        self.path.parent().map_or(u64::MAX, room_in)
    }

    /// Commits `ops` atomically; resolves once they are durable.
    pub async fn write(&self, ops: Vec<Op>) -> Result<(), StoreError> {
        self.queue(ops).await
    }

    /// [`Store::write`], with `ops` queued at once, before the caller's
    /// next await: writes commit in the order they are queued, so one
    /// queued under a lock comes before any queued after the lock's next
    /// holder saw what it guards.
    pub fn queue(&self, ops: Vec<Op>) -> impl Future<Output = Result<(), StoreError>> + '_ {
        let t0 = std::time::Instant::now();
        let sent = self.send(ops);
        async move {
            let r = match sent?.await {
                Ok(Ok(())) => Ok(()),
                Ok(Err(e)) => Err(StoreError::Write(e)),
                Err(_) => Err(StoreError::Closed),
            };
            self.db_write.observe(t0.elapsed());
            r
        }
    }

    fn send(&self, ops: Vec<Op>) -> Result<oneshot::Receiver<Result<(), String>>, StoreError> {
        let (reply, done) = oneshot::channel();
        let tx = self.tx.lock().map_err(|_| StoreError::Closed)?;
        let tx = tx.as_ref().ok_or(StoreError::Closed)?;
        tx.send((ops, reply)).map_err(|_| StoreError::Closed)?;
        Ok(done)
    }

    /// Flushes pending writes and stops the writer (blocking).
    pub fn close(&self) {
        if let Ok(mut tx) = self.tx.lock() {
            tx.take();
        }
        let handle = self.writer.lock().ok().and_then(|mut w| w.take());
        if let Some(h) = handle {
            let _ = h.join();
        }
        let cp = self.checkpointer.lock().ok().and_then(|mut c| c.take());
        if let Some((stop, h)) = cp {
            drop(stop);
            let _ = h.join();
        }
        // Nothing writes any more: the next coordinator may take the folder.
        drop(self.lock.lock().ok().and_then(|mut l| l.take()));
    }

    fn with_read<T>(
        &self,
        f: impl FnOnce(&Connection) -> Result<T, rusqlite::Error>,
    ) -> Result<T, StoreError> {
        let conn = self.read.lock().map_err(|_| StoreError::Closed)?;
        Ok(f(&conn)?)
    }

    /// The registered workers, newest first (at most
    /// [`REMEMBERED_WORKERS`]: [`Store::open`] drops older rows).
    pub fn load_workers(&self) -> Result<Vec<StoredWorker>, StoreError> {
        self.with_read(|c| {
            let mut stmt = c.prepare(
                "SELECT id, name, slots, left_ms IS NOT NULL FROM workers
                 ORDER BY registered_ms DESC",
            )?;
            let rows = stmt
                .query_map([], |r| {
                    Ok(StoredWorker {
                        id: r.get(0)?,
                        name: r.get(1)?,
                        slots: r.get(2)?,
                        left: r.get(3)?,
                    })
                })?
                .collect::<Result<Vec<_>, _>>()?;
            Ok(rows)
        })
    }

    /// Whether the last commit the writer tried was refused for a full disk
    /// (until one commits again).
    pub fn disk_full(&self) -> bool {
        self.disk_full.load(Ordering::Relaxed)
    }

    /// Is the database usable?
    pub fn ping(&self) -> Result<(), StoreError> {
        self.with_read(|c| c.query_row("SELECT count(*) FROM jobs", [], |r| r.get::<_, i64>(0)))?;
        if self.tx.lock().map(|t| t.is_none()).unwrap_or(true) {
            return Err(StoreError::Closed);
        }
        Ok(())
    }

    pub fn film(&self, job_id: &str) -> Result<Option<Vec<u8>>, StoreError> {
        // Apart from the shared read connection: a film is up to about
        // 1.3 GB, and that connection answers `/readyz` and scene lookups,
        // which must not wait seconds behind it.
        self.read_apart(|r| {
            // One snapshot for the head and its parts.
            let c = r.0.unchecked_transaction()?;
            let head: Option<Vec<u8>> = c
                .query_row("SELECT data FROM films WHERE job_id = ?1", [job_id], |r| {
                    r.get(0)
                })
                .optional()?;
            Ok(head.map(|h| with_parts(&c, job_id, FILM, h)).transpose()?)
        })
    }

    pub fn scene(&self, hash: &str) -> Result<Option<Vec<u8>>, StoreError> {
        self.with_read(|c| {
            c.query_row("SELECT json FROM scenes WHERE hash = ?1", [hash], |r| {
                r.get(0)
            })
            .optional()
        })
    }

    /// Every job, and for the unfinished ones their scene: with
    /// [`Store::for_each_unit`], everything needed to resume. A row with a
    /// negative seq is logged and skipped.
    pub fn load(&self) -> Result<Vec<LoadedJob>, StoreError> {
        self.with_read(|c| {
            let mut stmt = c.prepare(
                "SELECT id, seq, name, priority, scene_hash, settings, state, created_ms,
                        started_ms, finished_ms, error, idem_key, request_hash, non_finite
                 FROM jobs ORDER BY seq",
            )?;
            let rows = stmt
                .query_map([], |r| {
                    let id: String = r.get(0)?;
                    let Some(seq) = seq_of_row(r.get(1)?, &id) else {
                        return Ok(None);
                    };
                    Ok(Some(JobRow {
                        id,
                        seq,
                        name: r.get(2)?,
                        priority: r.get(3)?,
                        scene_hash: r.get(4)?,
                        settings_json: r.get(5)?,
                        state: r.get(6)?,
                        created_ms: r.get::<_, i64>(7)? as u64,
                        started_ms: r.get::<_, Option<i64>>(8)?.map(|v| v as u64),
                        finished_ms: r.get::<_, Option<i64>>(9)?.map(|v| v as u64),
                        error: r.get(10)?,
                        idempotency_key: r.get(11)?,
                        request_hash: r.get(12)?,
                        end_summary_json: r.get(13)?,
                    }))
                })?
                .collect::<Result<Vec<_>, _>>()?;
            let mut out = Vec::with_capacity(rows.len());
            // Each scene read once: a thousand queued jobs of one 1 MiB
            // scene held a gigabyte here at a restart.
            let mut scenes: std::collections::HashMap<String, Option<std::sync::Arc<Vec<u8>>>> =
                std::collections::HashMap::new();
            for row in rows.into_iter().flatten() {
                let open = !matches!(row.state.as_str(), "completed" | "failed" | "canceled");
                let (scene_json, film_bytes) = if open {
                    let scene = match scenes.get(&row.scene_hash) {
                        Some(known) => known.clone(),
                        None => {
                            let read: Option<Vec<u8>> = c
                                .query_row(
                                    "SELECT json FROM scenes WHERE hash = ?1",
                                    [&row.scene_hash],
                                    |r| r.get(0),
                                )
                                .optional()?;
                            let read = read.map(std::sync::Arc::new);
                            scenes.insert(row.scene_hash.clone(), read.clone());
                            read
                        }
                    };
                    (scene, 0)
                } else {
                    // (SQLite's LENGTH of a blob column reads none of it.)
                    let n: i64 = c
                        .prepare_cached(
                            "SELECT COALESCE((SELECT LENGTH(data) FROM films WHERE job_id = ?1), 0)
                                  + (SELECT COALESCE(SUM(LENGTH(data)), 0) FROM blob_parts
                                     WHERE job_id = ?1)",
                        )?
                        .query_row([&row.id], |r| r.get(0))?;
                    (None, u64::try_from(n).unwrap_or(0))
                };
                out.push(LoadedJob {
                    row,
                    scene_json,
                    film_bytes,
                });
            }
            Ok(out)
        })
    }

    /// The Idempotency-Keys of the job rows [`Store::load`] skips for a
    /// negative seq, each with its job id: the store's unique index keeps
    /// them taken, so the coordinator keeps them too, to answer their
    /// retries with why (a 503 from the index otherwise).
    pub fn skipped_keys(&self) -> Result<Vec<(String, String)>, StoreError> {
        self.with_read(|c| {
            let mut stmt =
                c.prepare("SELECT idem_key, id FROM jobs WHERE seq < 0 AND idem_key IS NOT NULL")?;
            stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?
                .collect()
        })
    }

    /// Calls `f` with each stored unit of job `job_id` ([`Reader::for_each_unit`]).
    pub fn for_each_unit(
        &self,
        job_id: &str,
        f: impl FnMut(u32, &[u8], Option<&str>),
    ) -> Result<u64, StoreError> {
        self.with_read(|c| Reader(c).for_each_unit(job_id, f))
    }

    /// Job `job_id`'s partial film, if its units were ever folded.
    pub fn partial(&self, job_id: &str) -> Result<Option<StoredPartial>, StoreError> {
        self.with_read(|c| Reader(c).partial(job_id))
    }

    /// Runs `f` on a connection of its own: a long read (folding a job's
    /// units) neither waits for nor holds up the shared reader that
    /// `/readyz` and images use. Each statement is its own read
    /// transaction, so reading in short statements
    /// ([`Reader::units_after`]) keeps no snapshot open that would stop the
    /// WAL from being checkpointed and reset.
    pub fn read_apart<T>(
        &self,
        f: impl FnOnce(&Reader<'_>) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        let conn = open_conn(&self.path, self.durability)?;
        f(&Reader(&conn))
    }
}

/// Reads of a job's running state, on some connection.
pub struct Reader<'a>(&'a Connection);

impl Reader<'_> {
    /// Calls `f` with each stored unit of job `job_id`: the unit, its
    /// result, and the worker that sent it (absent in rows written before
    /// workers were recorded). One row at a time, borrowed from SQLite:
    /// unfolded rows can be many times the job's film, so a restart must
    /// not read them all into memory first. Returns how many rows there
    /// were (rows naming no unit, skipped, too).
    pub fn for_each_unit(
        &self,
        job_id: &str,
        f: impl FnMut(u32, &[u8], Option<&str>),
    ) -> Result<u64, rusqlite::Error> {
        let (n, _) = self.units_after(job_id, -1, u32::MAX, f)?;
        Ok(u64::from(n))
    }

    /// Up to `limit` of job `job_id`'s stored rows after `after` (a unit
    /// column value; -1 for all), lowest first, each given to `f` as by
    /// [`Reader::for_each_unit`]. Returns how many rows there were and the
    /// last one's unit column, to continue after.
    pub fn units_after(
        &self,
        job_id: &str,
        after: i64,
        limit: u32,
        mut f: impl FnMut(u32, &[u8], Option<&str>),
    ) -> Result<(u32, i64), rusqlite::Error> {
        let mut stmt = self.0.prepare_cached(
            "SELECT unit, data, worker_id FROM units WHERE job_id = ?1 AND unit > ?2
             ORDER BY unit LIMIT ?3",
        )?;
        let mut rows = stmt.query(params![job_id, after, i64::from(limit)])?;
        let (mut n, mut last) = (0, after);
        while let Some(r) = rows.next()? {
            n += 1;
            last = r.get(0)?;
            if let Some(unit) = unit_of_row(last, job_id) {
                f(
                    unit,
                    r.get_ref(1)?.as_blob()?,
                    r.get_ref(2)?.as_str_or_null()?,
                );
            }
        }
        Ok((n, last))
    }

    pub fn partial(&self, job_id: &str) -> Result<Option<StoredPartial>, rusqlite::Error> {
        // One snapshot for the head and its parts: a job's end between the
        // two left a head without its parts, unreadable.
        let c = self.0.unchecked_transaction()?;
        let head = c
            .query_row(
                "SELECT film, done, summary FROM partials WHERE job_id = ?1",
                [job_id],
                |r| {
                    Ok(StoredPartial {
                        film: r.get(0)?,
                        done: r.get(1)?,
                        summary: r.get(2)?,
                    })
                },
            )
            .optional()?;
        head.map(|mut p| {
            p.film = with_parts(&c, job_id, PARTIAL, std::mem::take(&mut p.film))?;
            Ok(p)
        })
        .transpose()
    }
}

/// The `blob` column of `blob_parts` for a job's film, and for its
/// partial's.
const FILM: &str = "film";
const PARTIAL: &str = "partial";

/// The longest part a blob is stored in: well under SQLite's longest value
/// and row (`SQLITE_LIMIT_LENGTH`, a billion bytes as built), which holds
/// the row's other columns too.
const PART_BYTES: usize = 1 << 28;

/// `head` (a blob's first part) followed by its other parts, in order.
fn with_parts(
    c: &Connection,
    job_id: &str,
    blob: &str,
    mut head: Vec<u8>,
) -> Result<Vec<u8>, rusqlite::Error> {
    // Room for all at once: growing by doubling held twice a large film.
    let rest: i64 = c
        .prepare_cached(
            "SELECT COALESCE(SUM(LENGTH(data)), 0) FROM blob_parts WHERE job_id = ?1 AND blob = ?2",
        )?
        .query_row(params![job_id, blob], |r| r.get(0))?;
    head.reserve_exact(usize::try_from(rest).unwrap_or(0));
    let mut stmt = c.prepare_cached(
        "SELECT data FROM blob_parts WHERE job_id = ?1 AND blob = ?2 ORDER BY part",
    )?;
    let mut rows = stmt.query(params![job_id, blob])?;
    while let Some(r) = rows.next()? {
        head.extend_from_slice(r.get_ref(0)?.as_blob()?);
    }
    Ok(head)
}

/// `bytes` cut into parts short enough for `conn` (half its longest value
/// and row, at most [`PART_BYTES`]): the first, and the rest. An empty blob
/// is one empty part.
fn split_parts<'a>(
    conn: &Connection,
    bytes: &'a [u8],
) -> Result<(&'a [u8], std::slice::Chunks<'a, u8>), rusqlite::Error> {
    let longest = conn.limit(rusqlite::limits::Limit::SQLITE_LIMIT_LENGTH)?;
    let part = usize::try_from(longest / 2)
        .unwrap_or(0)
        .clamp(1, PART_BYTES);
    let (head, rest) = bytes.split_at(bytes.len().min(part));
    Ok((head, rest.chunks(part)))
}

/// Deletes job `job_id`'s partial film, its row and its parts.
fn delete_partial(conn: &Connection, job_id: &str) -> Result<(), rusqlite::Error> {
    conn.prepare_cached("DELETE FROM partials WHERE job_id = ?1")?
        .execute([job_id])?;
    delete_parts(conn, job_id, PARTIAL)
}

/// Deletes the parts after the first of job `job_id`'s `blob`.
fn delete_parts(conn: &Connection, job_id: &str, blob: &str) -> Result<(), rusqlite::Error> {
    conn.prepare_cached("DELETE FROM blob_parts WHERE job_id = ?1 AND blob = ?2")?
        .execute(params![job_id, blob])?;
    Ok(())
}

/// Stores `parts` as the parts after the first of job `job_id`'s `blob`,
/// which has none ([`delete_parts`]).
fn insert_parts<'a>(
    conn: &Connection,
    job_id: &str,
    blob: &str,
    parts: impl Iterator<Item = &'a [u8]>,
) -> Result<(), rusqlite::Error> {
    let mut insert = conn.prepare_cached(
        "INSERT INTO blob_parts(job_id, blob, part, data) VALUES (?1, ?2, ?3, ?4)",
    )?;
    for (i, data) in parts.enumerate() {
        let part = i64::try_from(i + 1).unwrap_or(i64::MAX);
        insert.execute(params![job_id, blob, part, data])?;
    }
    Ok(())
}

/// A job row's sequence number, if it is one: a negative one (a damaged
/// or hand-edited row) read as a `u64` near `u64::MAX`, and the next
/// submission's number overflowed.
fn seq_of_row(v: i64, job_id: &str) -> Option<u64> {
    let seq = u64::try_from(v).ok();
    if seq.is_none() {
        tracing::error!(job = %job_id, seq = v, "stored job has no valid seq; skipped");
    }
    seq
}

/// A row's unit number, if it is one (a number past `u32` is not, and
/// would alias another unit if cut).
fn unit_of_row(v: i64, job_id: &str) -> Option<u32> {
    let unit = u32::try_from(v).ok();
    if unit.is_none() {
        tracing::error!(job = %job_id, unit = v, "stored row names no unit; skipped");
    }
    unit
}

// Cached statements: parsing the SQL again per unit cost as much as the
// insert itself.
fn apply(conn: &Connection, op: &Op) -> Result<(), rusqlite::Error> {
    match op {
        Op::Scene { hash, json } => {
            conn.prepare_cached("INSERT OR IGNORE INTO scenes(hash, json) VALUES (?1, ?2)")?
                .execute(params![hash, json.as_slice()])?;
        }
        Op::Job(j) => {
            conn.prepare_cached(
                "INSERT INTO jobs(id, seq, name, priority, scene_hash, settings, state, created_ms,
                                  started_ms, finished_ms, error, idem_key, request_hash, non_finite)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14)",
            )?
            .execute(params![
                    j.id,
                    j.seq as i64,
                    j.name,
                    j.priority,
                    j.scene_hash,
                    j.settings_json,
                    j.state,
                    j.created_ms as i64,
                    j.started_ms.map(|v| v as i64),
                    j.finished_ms.map(|v| v as i64),
                    j.error,
                    j.idempotency_key,
                    j.request_hash,
                    j.end_summary_json,
                ])?;
        }
        Op::Started { id, started_ms } => {
            conn.prepare_cached(
                "UPDATE jobs SET started_ms = ?2, state = 'running'
                 WHERE id = ?1 AND state = 'queued'",
            )?
            .execute(params![id, *started_ms as i64])?;
        }
        Op::Unit {
            job_id,
            unit,
            data,
            worker_id,
        } => {
            // Only for a job not ended on disk: a result in flight when its
            // job was canceled, or forgotten, would commit after the end's
            // `DELETE` and stay forever (`load` reads no units of ended
            // jobs, and nothing reads those of a job without a row). A
            // lease exists only once its job's row has committed.
            conn.prepare_cached(
                "INSERT OR IGNORE INTO units(job_id, unit, data, worker_id)
                 SELECT ?1, ?2, ?3, ?4 WHERE EXISTS (
                   SELECT 1 FROM jobs WHERE id = ?1
                   AND state NOT IN ('completed', 'failed', 'canceled'))",
            )?
            .execute(params![job_id, i64::from(*unit), data, worker_id])?;
        }
        Op::Worker {
            id,
            name,
            slots,
            registered_ms,
        } => {
            conn.prepare_cached(
                "INSERT OR REPLACE INTO workers(id, name, slots, registered_ms)
                 VALUES (?1, ?2, ?3, ?4)",
            )?
            .execute(params![id, name, slots, *registered_ms as i64])?;
            // The table's bound while running, as `Store::open`'s at a start
            // (by insertion order: one rowid range, a row or none each
            // time): a worker registering in a loop grew it without end.
            // Like that one it drops the oldest rows whatever they hold: a
            // worker that left 10 000 registrations ago is no longer retired
            // after a restart (its id is still refused until then).
            conn.prepare_cached(
                "DELETE FROM workers WHERE rowid <= (SELECT max(rowid) FROM workers) - ?1",
            )?
            .execute([REMEMBERED_WORKERS as i64])?;
        }
        Op::WorkerLeft { id, left_ms } => {
            // A worker whose registration was not stored has no row: one
            // is made, so its retirement holds all the same.
            conn.prepare_cached(
                "INSERT INTO workers(id, name, slots, registered_ms, left_ms)
                 VALUES (?1, '', 1, ?2, ?2)
                 ON CONFLICT(id) DO UPDATE SET left_ms = ?2",
            )?
            .execute(params![id, *left_ms as i64])?;
        }
        Op::Fold {
            job_id,
            partial,
            consumed,
        } => {
            // Only for a job still running on disk: one that ended has its
            // film, and its rows are gone already.
            let running: bool = conn
                .prepare_cached(
                    "SELECT EXISTS (SELECT 1 FROM jobs WHERE id = ?1
                       AND state NOT IN ('completed', 'failed', 'canceled'))",
                )?
                .query_row([job_id], |r| r.get(0))?;
            if running {
                // What the new partial replaces goes first, the rows and
                // the old partial: SQLite reuses the pages freed for it in
                // the same transaction, and the file does not grow by a
                // partial (20-30 bytes a pixel) at each fold, on a volume
                // that may be nearly full.
                let mut delete =
                    conn.prepare_cached("DELETE FROM units WHERE job_id = ?1 AND unit = ?2")?;
                for unit in consumed {
                    delete.execute(params![job_id, i64::from(*unit)])?;
                }
                delete_partial(conn, job_id)?;
                let (head, rest) = split_parts(conn, &partial.film)?;
                conn.prepare_cached(
                    "INSERT INTO partials(job_id, film, done, summary) VALUES (?1, ?2, ?3, ?4)",
                )?
                .execute(params![job_id, head, partial.done, partial.summary])?;
                insert_parts(conn, job_id, PARTIAL, rest)?;
            }
        }
        Op::Finish {
            id,
            state,
            finished_ms,
            error,
            end_summary_json,
            film,
        } => {
            conn.prepare_cached(
                "UPDATE jobs SET state = ?2, finished_ms = ?3, error = ?4, non_finite = ?5
                 WHERE id = ?1",
            )?
            .execute(params![
                id,
                state,
                *finished_ms as i64,
                error,
                end_summary_json
            ])?;
            // The rows the film replaces go first (their pages are reused
            // for it, as in a fold).
            conn.prepare_cached("DELETE FROM units WHERE job_id = ?1")?
                .execute([id])?;
            delete_partial(conn, id)?;
            if let Some(film) = film {
                // Not for a job forgotten meanwhile: its film would stay,
                // named by no job.
                let (head, rest) = split_parts(conn, film)?;
                // An end written again replaces the film it stored.
                delete_parts(conn, id, FILM)?;
                let kept = conn
                    .prepare_cached(
                        "INSERT OR REPLACE INTO films(job_id, data)
                         SELECT ?1, ?2 WHERE EXISTS (SELECT 1 FROM jobs WHERE id = ?1)",
                    )?
                    .execute(params![id, head])?;
                if kept > 0 {
                    insert_parts(conn, id, FILM, rest)?;
                }
            }
        }
        #[cfg(test)]
        Op::CapPages(spare) => {
            let pages: i64 = conn.query_row("PRAGMA page_count", [], |r| r.get(0))?;
            let cap = spare.map_or(i64::from(u32::MAX - 1), |n| pages + i64::from(n));
            conn.pragma_update(None, "max_page_count", cap)?;
        }
        Op::Forget { ids } => {
            let mut scenes = Vec::new();
            for id in ids {
                let hash: Option<String> = conn
                    .prepare_cached(
                        "SELECT scene_hash FROM jobs WHERE id = ?1
                         AND state NOT IN ('queued', 'running')",
                    )?
                    .query_row([id], |r| r.get(0))
                    .optional()?;
                let Some(hash) = hash else { continue };
                scenes.push(hash);
                for sql in [
                    "DELETE FROM jobs WHERE id = ?1",
                    "DELETE FROM films WHERE job_id = ?1",
                    "DELETE FROM blob_parts WHERE job_id = ?1",
                    "DELETE FROM units WHERE job_id = ?1",
                    "DELETE FROM partials WHERE job_id = ?1",
                ] {
                    conn.prepare_cached(sql)?.execute([id])?;
                }
            }
            // A scene is kept while any job names it: a job submitted
            // meanwhile with the same scene committed before this did (one
            // writer), and one submitted after puts it back.
            scenes.sort_unstable();
            scenes.dedup();
            for hash in scenes {
                conn.prepare_cached(
                    "DELETE FROM scenes WHERE hash = ?1
                     AND NOT EXISTS (SELECT 1 FROM jobs WHERE scene_hash = ?1)",
                )?
                .execute([hash])?;
            }
        }
    }
    Ok(())
}

fn commit(conn: &mut Connection, batches: &[&[Op]]) -> Result<(), rusqlite::Error> {
    let tx = conn.transaction()?;
    for ops in batches {
        for op in *ops {
            apply(&tx, op)?;
        }
    }
    tx.commit()
}

fn writer_loop(
    mut conn: Connection,
    rx: mpsc::Receiver<Batch>,
    frames: &AtomicI64,
    page: i64,
    dir: &Path,
    disk_full: &AtomicBool,
) {
    while let Ok(first) = rx.recv() {
        // (The volume is asked only when there is a WAL; a few
        // microseconds a commit.)
        let wal = wal_bytes(dir);
        if wal > 0 {
            let limit = wal_limit(dir);
            if limit >= WAL_LIMIT_BYTES {
                rewind_wal(&conn, frames, page, limit);
            } else if wal > limit {
                // A volume short of room: the WAL's bytes go back to it now
                // (a passive rewind reuses the file, and did not even do
                // that while a reader held an old snapshot).
                match truncate_wal(&conn, frames) {
                    Ok(true) => {}
                    Ok(false) => tracing::debug!("readers kept the WAL from being emptied"),
                    Err(e) => tracing::warn!(error = %e, "WAL checkpoint failed"),
                }
            }
        }
        let mut pending = vec![first];
        // Group commit: whatever else is already waiting joins this
        // transaction (bounded so one commit never grows without end).
        while pending.len() < 256 {
            match rx.try_recv() {
                Ok(b) => pending.push(b),
                Err(_) => break,
            }
        }
        let all: Vec<&[Op]> = pending.iter().map(|(ops, _)| ops.as_slice()).collect();
        if commit(&mut conn, &all).is_ok() {
            disk_full.store(false, Ordering::Relaxed);
            for (_, reply) in pending {
                let _ = reply.send(Ok(()));
            }
            continue;
        }
        // Something in the group failed: commit each batch on its own so
        // one bad batch cannot fail the others.
        let mut full = false;
        let mut replies = Vec::with_capacity(pending.len());
        for (ops, reply) in pending {
            let r = commit(&mut conn, &[ops.as_slice()]).map_err(|e| {
                full |= is_full(&e);
                tracing::error!(error = %e, "store write failed");
                e.to_string()
            });
            if r.is_ok() {
                full = false;
            }
            replies.push((reply, r));
        }
        // Told before anyone hears of the writes: a scrape after a refusal
        // shows it.
        disk_full.store(full, Ordering::Relaxed);
        for (reply, r) in replies {
            let _ = reply.send(r);
        }
        if full {
            empty_wal(&conn, frames);
        }
    }
}

/// Whether `e` is SQLite's "database or disk is full".
fn is_full(e: &rusqlite::Error) -> bool {
    e.sqlite_error_code() == Some(rusqlite::ErrorCode::DiskFull)
}

/// After a write the disk refused: copies the WAL into the database and
/// cuts it to nothing, giving the volume back what the WAL held. The WAL
/// grows up to [`WAL_LIMIT_BYTES`] before the writer rewinds it, so on a
/// small volume it took all the room left, and then every checkpoint
/// (which grows the database) failed too: the coordinator answered 503
/// until the volume grew, and room freed by hand was filled by the WAL
/// again within seconds. This fails while the database has no room to
/// grow; the next refused write tries again.
fn empty_wal(c: &Connection, frames: &AtomicI64) {
    match truncate_wal(c, frames) {
        Ok(true) => {
            tracing::warn!("the disk was full: the WAL is copied into the database and emptied");
        }
        Ok(false) => {
            tracing::warn!("the disk is full, and readers keep the WAL from being emptied")
        }
        Err(e) => tracing::warn!(error = %e, "the disk is full, and the WAL could not be emptied"),
    }
}

/// Copies the whole WAL into the database and cuts the file to nothing,
/// waiting for readers (the busy timeout); whether it got that far.
fn truncate_wal(c: &Connection, frames: &AtomicI64) -> Result<bool, rusqlite::Error> {
    let busy: i64 = c.query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |r| r.get(0))?;
    if busy == 0 {
        frames.store(0, Ordering::Relaxed);
    }
    Ok(busy == 0)
}

#[cfg(test)]
pub(crate) mod tests;
