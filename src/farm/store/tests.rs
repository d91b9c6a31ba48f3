//! The store's unit tests: opening and locking a data folder, loading old
//! rows, folds and forgetting, blobs in parts, the WAL's bound and full disks.

use super::*;

/// A data folder that is a file, or a database another program made,
/// is refused in a few words: "File exists", and the whole schema
/// quoted in SQLite's message, before.
#[test]
fn a_folder_that_is_not_one_of_ours_is_refused_plainly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("afile");
    std::fs::write(&file, "x").expect("write");
    let e = Store::open(&file, "r1", "l1", Durability::Process).expect_err("a file");
    assert!(e.to_string().ends_with("afile: not a folder"), "{e}");
    let other = dir.path().join("other");
    std::fs::create_dir(&other).expect("mkdir");
    let conn = Connection::open(other.join("farm.sqlite3")).expect("open");
    conn.execute_batch("CREATE TABLE jobs (x INTEGER); CREATE TABLE units (y INTEGER);")
        .expect("another program's tables");
    drop(conn);
    let e = Store::open(&other, "r1", "l1", Durability::Process).expect_err("not ours");
    let said = e.to_string();
    assert!(
        said.contains("farm.sqlite3 is not a portalfarm database ("),
        "{said}"
    );
    assert!(!said.contains("CREATE") && !said.contains('\n'), "{said}");
}

#[test]
fn durability_sets_the_sqlite_sync_level() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("x.sqlite3");
    for (d, level) in [(Durability::Process, 1), (Durability::Power, 2)] {
        let conn = open_conn(&path, d).expect("open");
        let got: i64 = conn
            .query_row("PRAGMA synchronous", [], |r| r.get(0))
            .expect("pragma");
        assert_eq!(got, level, "{d:?}");
    }
    let store = Store::open(dir.path(), "r1", "l1", Durability::Power).expect("open");
    store.close();
}

/// A stored film (up to about 1.3 GB) is read beside the shared read
/// connection, not on it: `/readyz` and scene lookups waited behind
/// every image fetch of a finished job. Here the shared connection is
/// held throughout, and the film is read.
#[test]
fn films_are_read_beside_the_shared_read_connection() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = std::sync::Arc::new(
        Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open"),
    );
    let held = store.read.lock().expect("read connection");
    let (tx, rx) = std::sync::mpsc::channel();
    let s2 = store.clone();
    std::thread::spawn(move || {
        let _ = tx.send(s2.film("job_none").map_err(|e| e.to_string()));
    });
    let got = rx.recv_timeout(std::time::Duration::from_secs(10));
    drop(held);
    assert_eq!(got, Ok(Ok(None)));
    store.close();
}

/// Jobs of one scene are loaded with one copy of its text between them.
#[test]
fn jobs_of_one_scene_load_one_copy_of_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    for (id, seq, scene) in [("a", 1, "s1"), ("b", 2, "s1"), ("c", 3, "s2")] {
        let mut row = job_row(id);
        (row.seq, row.scene_hash) = (seq, scene.into());
        let ops = vec![
            Op::Scene {
                hash: scene.into(),
                json: Arc::new(scene.as_bytes().to_vec()),
            },
            Op::Job(Box::new(row)),
        ];
        rt.block_on(store.write(ops)).expect("write");
    }
    let jobs = store.load().expect("load");
    let scene = |id: &str| {
        jobs.iter()
            .find(|j| j.row.id == id)
            .and_then(|j| j.scene_json.clone())
            .expect("a scene")
    };
    assert!(Arc::ptr_eq(&scene("a"), &scene("b")), "one copy");
    assert!(!Arc::ptr_eq(&scene("a"), &scene("c")));
    assert_eq!(scene("c").as_slice(), b"s2");
    store.close();
}

#[test]
fn a_data_folder_has_one_coordinator_at_a_time() {
    let dir = tempfile::tempdir().expect("tempdir");
    let first = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    match Store::open(dir.path(), "r1", "l1", Durability::Process) {
        Err(e @ StoreError::InUse(_)) => {
            let msg = e.to_string();
            assert!(msg.contains(&dir.path().display().to_string()), "{msg}");
        }
        other => panic!("a second store opened: {other:?}"),
    }
    first.close();
    // Released by close (a coordinator's shutdown), before the drop:
    // the next coordinator may take over.
    let again = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("reopen");
    again.close();
    drop(first);
}

#[test]
fn a_data_folder_that_is_a_file_is_named_in_the_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("afile");
    std::fs::write(&file, b"x").expect("write");
    let err = Store::open(&file, "r1", "l1", Durability::Process).expect_err("a file");
    assert!(err.to_string().contains("afile"), "{err}");
}

/// A queued job's row, for tests of what is stored with it.
pub(crate) fn job_row(id: &str) -> JobRow {
    JobRow {
        id: id.into(),
        seq: 1,
        name: id.into(),
        priority: 0,
        scene_hash: "h".into(),
        settings_json: "{}".into(),
        state: "queued".into(),
        created_ms: 0,
        started_ms: None,
        finished_ms: None,
        error: None,
        idempotency_key: None,
        request_hash: None,
        end_summary_json: None,
    }
}

/// Job `id`'s end as completed, with `film`.
pub(crate) fn completed(id: &str, film: Option<Vec<u8>>) -> Op {
    Op::Finish {
        id: id.into(),
        state: "completed".into(),
        finished_ms: 1,
        error: None,
        end_summary_json: "{}".into(),
        film,
    }
}

fn unit_rows(store: &Store) -> i64 {
    store
        .with_read(|c| c.query_row("SELECT COUNT(*) FROM units", [], |r| r.get(0)))
        .expect("count")
}

/// A data folder from before units named their worker gets the column,
/// and its old rows load with no worker.
#[tokio::test]
async fn old_unit_rows_load_without_a_worker() {
    let dir = tempfile::tempdir().expect("tempdir");
    {
        let c = Connection::open(dir.path().join("farm.sqlite3")).expect("sqlite");
        c.execute_batch(
            "CREATE TABLE units(job_id TEXT NOT NULL, unit INTEGER NOT NULL,
               data BLOB NOT NULL, PRIMARY KEY(job_id, unit));",
        )
        .expect("old schema");
    }
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    let unit = |u: u32, w: Option<&str>| Op::Unit {
        job_id: "j".into(),
        unit: u,
        data: vec![1],
        worker_id: w.map(str::to_string),
    };
    store
        .write(vec![
            Op::Job(Box::new(job_row("j"))),
            unit(0, Some("w")),
            unit(1, None),
        ])
        .await
        .expect("write");
    let mut units = Vec::new();
    let n = store
        .for_each_unit("j", |u, _, w| units.push((u, w.map(str::to_string))))
        .expect("units");
    assert_eq!(n, 2);
    units.sort();
    assert_eq!(units, [(0, Some("w".to_string())), (1, None)]);
}

/// A data folder from before workers could leave gets the column; its
/// workers load as not left, and a leave (also of a worker with no
/// row) is kept.
#[tokio::test]
async fn old_worker_rows_load_as_not_left() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    store.close();
    drop(store);
    {
        let c = Connection::open(dir.path().join("farm.sqlite3")).expect("sqlite");
        c.execute_batch(
            "ALTER TABLE workers DROP COLUMN left_ms;
             INSERT INTO workers VALUES ('w_old', 'old', 2, 1), ('w_gone', 'gone', 1, 2);",
        )
        .expect("old schema");
    }
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    let left = |id: &str| Op::WorkerLeft {
        id: id.into(),
        left_ms: 3,
    };
    store
        .write(vec![left("w_gone"), left("w_unstored")])
        .await
        .expect("write");
    let mut rows = store.load_workers().expect("workers");
    rows.sort_by(|a, b| a.id.cmp(&b.id));
    let got: Vec<(&str, &str, u32, bool)> = rows
        .iter()
        .map(|w| (w.id.as_str(), w.name.as_str(), w.slots, w.left))
        .collect();
    assert_eq!(
        got,
        [
            ("w_gone", "gone", 1, true),
            ("w_old", "old", 2, false),
            ("w_unstored", "", 1, true)
        ]
    );
}

/// Registrations keep the workers table to [`REMEMBERED_WORKERS`] rows
/// while the store runs, not only at the next open: a worker registering
/// in a loop grew it without end. The newest rows stay.
#[tokio::test]
async fn registrations_keep_the_workers_table_bounded() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    let n = REMEMBERED_WORKERS + 3;
    let rows: Vec<Op> = (0..n)
        .map(|i| Op::Worker {
            id: format!("w_{i}"),
            name: "w".into(),
            slots: 1,
            registered_ms: i as u64,
        })
        .collect();
    store.write(rows).await.expect("write");
    let rows = store.load_workers().expect("workers");
    assert_eq!(rows.len(), REMEMBERED_WORKERS);
    assert_eq!(rows[0].id, format!("w_{}", n - 1), "the newest first");
    assert!(rows.iter().all(|w| w.id != "w_2"), "the oldest go");
}

/// A job row with a negative seq (damaged, or edited by hand) is
/// skipped at load: read as a `u64` it was near `u64::MAX`, and the
/// next submission's number overflowed. The other jobs load.
#[tokio::test]
async fn a_job_with_a_negative_seq_is_skipped_at_load() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    let mut b = job_row("b");
    b.seq = 2;
    store
        .write(vec![Op::Job(Box::new(job_row("a"))), Op::Job(Box::new(b))])
        .await
        .expect("write");
    store.close();
    drop(store);
    Connection::open(dir.path().join("farm.sqlite3"))
        .expect("sqlite")
        .execute("UPDATE jobs SET seq = -1 WHERE id = 'a'", [])
        .expect("damage");
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    let loaded: Vec<(String, u64)> = store
        .load()
        .expect("load")
        .into_iter()
        .map(|j| (j.row.id, j.row.seq))
        .collect();
    assert_eq!(loaded, [("b".to_string(), 2)]);
}

/// A result committed after its job's end (in flight when the job was
/// canceled) leaves no row behind; rows left by older versions go at
/// the next open.
#[tokio::test]
async fn no_unit_rows_outlive_their_job() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    let unit = |u: u32| Op::Unit {
        job_id: "j".into(),
        unit: u,
        data: vec![1, 2, 3],
        worker_id: Some("w".into()),
    };
    store
        .write(vec![Op::Job(Box::new(job_row("j"))), unit(0)])
        .await
        .expect("write");
    assert_eq!(unit_rows(&store), 1);
    store
        .write(vec![Op::Finish {
            id: "j".into(),
            state: "canceled".into(),
            finished_ms: 1,
            error: None,
            end_summary_json: "{}".into(),
            film: None,
        }])
        .await
        .expect("finish");
    store.write(vec![unit(1)]).await.expect("late unit");
    assert_eq!(unit_rows(&store), 0, "a late result stays out");
    // As an older version left it: a row of an ended job.
    store
        .with_read(|c| {
            c.execute(
                "INSERT INTO units(job_id, unit, data) VALUES ('j', 2, x'00')",
                [],
            )
        })
        .expect("insert");
    assert_eq!(unit_rows(&store), 1);
    drop(store);
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("reopen");
    assert_eq!(unit_rows(&store), 0, "cleaned at open");
}

/// Another renderer's units are not merged with this one's: reopening
/// under a new renderer drops the units of unfinished jobs and replaces
/// the lease key; the same renderer again changes nothing.
fn partial(tag: u8) -> StoredPartial {
    StoredPartial {
        film: vec![tag; 3],
        done: vec![tag],
        summary: "{}".into(),
    }
}

fn unit_ids(store: &Store, job: &str) -> Vec<u32> {
    let mut ids = Vec::new();
    store
        .for_each_unit(job, |u, _, _| ids.push(u))
        .expect("units");
    ids.sort_unstable();
    ids
}

/// Past the limit, the writer's checkpoint lets the next commit start
/// the WAL over, and the file is cut back to the limit; below it,
/// nothing happens. (On connections of its own: the store's
/// checkpointer would copy the WAL first.)
#[test]
fn a_wal_past_its_limit_starts_over() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("farm.sqlite3");
    let w = open_conn(&path, Durability::Process).expect("writer");
    w.pragma_update(None, "wal_autocheckpoint", 0)
        .expect("no autocheckpoint");
    let limit = 256 << 10;
    w.pragma_update(None, "journal_size_limit", limit)
        .expect("limit");
    w.execute_batch("CREATE TABLE t(b BLOB)").expect("table");
    let wal = || {
        std::fs::metadata(dir.path().join("farm.sqlite3-wal"))
            .expect("wal")
            .len()
    };
    let page: i64 = w
        .query_row("PRAGMA page_size", [], |r| r.get(0))
        .expect("page size");
    for i in 0..8 {
        w.execute("INSERT INTO t VALUES (?1)", [vec![i as u8; 1 << 20]])
            .expect("write");
    }
    // The frames as the checkpointer would have seen them.
    let frames = AtomicI64::new(wal() as i64 / (page + 24));
    let before = wal();
    assert!(before > 4 << 20, "{before} bytes");
    rewind_wal(&w, &frames, page, i64::MAX);
    assert!(frames.load(Ordering::Relaxed) > 0, "below the limit");
    rewind_wal(&w, &frames, page, limit);
    assert_eq!(frames.load(Ordering::Relaxed), 0);
    w.execute("INSERT INTO t VALUES (?1)", [vec![9u8; 1 << 10]])
        .expect("write");
    assert!(wal() <= limit as u64, "{} bytes, {before} before", wal());
}

/// The writer says whether its last commit was refused for a full disk
/// (here: past `max_page_count`), and stops saying so once one commits.
#[test]
fn the_writer_tells_a_full_disk_until_a_commit_lands() {
    let dir = tempfile::tempdir().expect("tempdir");
    Store::open(dir.path(), "r1", "l1", Durability::Process)
        .expect("schema")
        .close();
    let conn = open_conn(&dir.path().join("farm.sqlite3"), Durability::Process).expect("open");
    let pages: i64 = conn
        .query_row("PRAGMA page_count", [], |r| r.get(0))
        .expect("pages");
    conn.pragma_update(None, "max_page_count", pages + 16)
        .expect("cap");
    let (tx, rx) = mpsc::channel::<Batch>();
    let full = Arc::new(AtomicBool::new(false));
    let writer_full = full.clone();
    let folder = dir.path().to_path_buf();
    let writer = std::thread::spawn(move || {
        writer_loop(conn, rx, &AtomicI64::new(0), 4096, &folder, &writer_full)
    });
    let write = |bytes: usize| {
        let (reply, answer) = oneshot::channel();
        let scene = Op::Scene {
            hash: format!("h{bytes}"),
            json: Arc::new(vec![b'x'; bytes]),
        };
        tx.send((vec![scene], reply)).expect("send");
        answer.blocking_recv().expect("answer")
    };
    assert!(write(1 << 20).is_err(), "past the cap");
    assert!(full.load(Ordering::Relaxed));
    assert!(write(16).is_ok());
    assert!(!full.load(Ordering::Relaxed));
    drop(tx);
    writer.join().expect("writer");
}

#[test]
fn the_wal_bound_is_a_quarter_of_a_small_volume_s_room() {
    assert_eq!(wal_limit_for_room(8 << 20), 2 << 20);
    assert_eq!(wal_limit_for_room(0), 0);
    assert_eq!(wal_limit_for_room(1 << 40), WAL_LIMIT_BYTES);
    assert_eq!(wal_limit_for_room(u64::MAX), WAL_LIMIT_BYTES);
    let dir = tempfile::tempdir().expect("tempdir");
    let here = wal_limit(dir.path());
    assert!(here > 0 && here <= WAL_LIMIT_BYTES, "{here}");
}

/// A write the database cannot take (here: past `max_page_count`, as
/// a full volume refuses it) is known as such, and then the WAL is
/// copied in and cut to nothing, which is what frees a full volume.
#[test]
fn a_full_database_empties_its_wal() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("farm.sqlite3");
    let w = open_conn(&path, Durability::Process).expect("writer");
    w.pragma_update(None, "wal_autocheckpoint", 0)
        .expect("no autocheckpoint");
    w.execute_batch("CREATE TABLE t(b BLOB)").expect("table");
    let pages: i64 = w
        .query_row("PRAGMA page_count", [], |r| r.get(0))
        .expect("pages");
    w.pragma_update(None, "max_page_count", pages + 64)
        .expect("cap");
    let wal = || std::fs::metadata(dir.path().join("farm.sqlite3-wal")).map_or(0, |m| m.len());
    let mut refused = None;
    for i in 0..64 {
        if let Err(e) = w.execute("INSERT INTO t VALUES (?1)", [vec![i as u8; 64 << 10]]) {
            refused = Some(e);
            break;
        }
    }
    let e = refused.expect("the cap refuses a write");
    assert!(is_full(&e), "{e}");
    assert!(!is_full(&rusqlite::Error::InvalidQuery));
    assert!(wal() > 64 << 10, "{} bytes of WAL", wal());
    let frames = AtomicI64::new(123);
    empty_wal(&w, &frames);
    assert_eq!(wal(), 0);
    assert_eq!(frames.load(Ordering::Relaxed), 0);
    // What was written is in the database.
    let n: i64 = w
        .query_row("SELECT count(*) FROM t", [], |r| r.get(0))
        .expect("count");
    assert!(n > 0);
}

/// The room the fold threshold is bounded by is the data folder's
/// volume's: known (a real folder's), and no more than the volume holds.
#[test]
fn the_room_is_the_data_folders_volumes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    let room = store.room();
    let total = rustix::fs::statvfs(dir.path())
        .map(|s| s.f_blocks.saturating_mul(s.f_frsize))
        .expect("statvfs");
    assert!(room > 0 && room <= total, "{room} of {total}");
}

/// A fold replaces the partial and deletes exactly the rows it read:
/// one that commits after the read stays. A job's end removes its
/// partial, and a fold after the end stores nothing.
#[tokio::test]
async fn a_fold_takes_the_place_of_the_rows_it_read() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    let unit = |u: u32| Op::Unit {
        job_id: "j".into(),
        unit: u,
        data: vec![u as u8; 4],
        worker_id: None,
    };
    store
        .write(vec![Op::Job(Box::new(job_row("j"))), unit(0), unit(1)])
        .await
        .expect("write");
    // What a fold read: the rows there, no partial yet.
    let read = store
        .read_apart(|r| {
            let mut ids = Vec::new();
            r.for_each_unit("j", |u, _, _| ids.push(u))?;
            Ok((ids, r.partial("j")?))
        })
        .expect("read");
    assert_eq!(read.1, None);
    store.write(vec![unit(2)]).await.expect("a later row");
    let fold = |tag, consumed| Op::Fold {
        job_id: "j".into(),
        partial: partial(tag),
        consumed,
    };
    store.write(vec![fold(1, read.0)]).await.expect("fold");
    assert_eq!(unit_ids(&store, "j"), vec![2]);
    assert_eq!(store.partial("j").expect("partial"), Some(partial(1)));
    store.write(vec![fold(2, vec![2])]).await.expect("fold");
    assert_eq!(unit_ids(&store, "j"), Vec::<u32>::new());
    assert_eq!(store.partial("j").expect("partial"), Some(partial(2)));
    store.write(vec![unit(3)]).await.expect("row");
    store
        .write(vec![completed("j", Some(vec![9]))])
        .await
        .expect("finish");
    assert_eq!(store.partial("j").expect("partial"), None);
    store
        .write(vec![fold(3, vec![3])])
        .await
        .expect("late fold");
    assert_eq!(
        store.partial("j").expect("partial"),
        None,
        "a fold after the end"
    );
}

/// A forgotten job leaves nothing behind: row, film, film parts; its
/// scene goes with the last job that names it; a job not ended stays;
/// an end or a result written after the forgetting stores nothing.
#[test]
fn a_forgotten_job_leaves_no_rows() {
    use rusqlite::limits::Limit;
    let conn = Connection::open_in_memory().expect("open");
    conn.execute_batch(SCHEMA).expect("schema");
    // Films of over 1000 bytes are stored in parts.
    conn.set_limit(Limit::SQLITE_LIMIT_LENGTH, 1000)
        .expect("limit");
    let count = |sql: &str| -> i64 { conn.query_row(sql, [], |r| r.get(0)).expect("count") };
    let finish = completed;
    for (id, seq, scene) in [("a", 1, "s1"), ("b", 2, "s1"), ("c", 3, "s2")] {
        let mut row = job_row(id);
        (row.seq, row.scene_hash) = (seq, scene.into());
        let scene = Op::Scene {
            hash: scene.into(),
            json: Arc::new(b"{}".to_vec()),
        };
        apply(&conn, &scene).expect("scene");
        apply(&conn, &Op::Job(Box::new(row))).expect("job");
    }
    apply(&conn, &finish("a", Some(vec![7; 2500]))).expect("finish a");
    apply(&conn, &finish("b", None)).expect("finish b");
    assert!(
        count("SELECT count(*) FROM blob_parts") > 0,
        "a film in parts"
    );
    let forget = |ids: &[&str]| Op::Forget {
        ids: ids.iter().map(|s| s.to_string()).collect(),
    };
    apply(&conn, &forget(&["a", "c", "nobody"])).expect("forget");
    assert_eq!(count("SELECT count(*) FROM jobs WHERE id = 'a'"), 0);
    assert_eq!(count("SELECT count(*) FROM films"), 0);
    assert_eq!(count("SELECT count(*) FROM blob_parts"), 0);
    assert_eq!(
        count("SELECT count(*) FROM jobs WHERE id = 'c'"),
        1,
        "not ended"
    );
    assert_eq!(count("SELECT count(*) FROM scenes"), 2, "b names s1, c s2");
    apply(&conn, &forget(&["b"])).expect("forget b");
    assert_eq!(count("SELECT count(*) FROM scenes WHERE hash = 's1'"), 0);
    assert_eq!(count("SELECT count(*) FROM scenes WHERE hash = 's2'"), 1);
    apply(&conn, &finish("a", Some(vec![7; 2500]))).expect("a late end");
    assert_eq!(count("SELECT count(*) FROM films"), 0);
    assert_eq!(count("SELECT count(*) FROM blob_parts"), 0);
    // A row of a state this version does not know (restored as
    // failed, so forgotten in memory) goes from the store too.
    let mut odd = job_row("d");
    (odd.seq, odd.state) = (4, "paused".into());
    apply(&conn, &Op::Job(Box::new(odd))).expect("job d");
    apply(&conn, &forget(&["d"])).expect("forget d");
    assert_eq!(count("SELECT count(*) FROM jobs WHERE id = 'd'"), 0);
    // A result in flight when its job was forgotten leaves no row.
    apply(
        &conn,
        &Op::Unit {
            job_id: "a".into(),
            unit: 0,
            data: vec![1; 10],
            worker_id: None,
        },
    )
    .expect("late unit");
    assert_eq!(
        count("SELECT count(*) FROM units WHERE job_id = 'a'"),
        0,
        "orphan unit"
    );
}

/// Films longer than SQLite's longest value (a billion bytes; an
/// 8192x8192 frame encodes to more) are stored in parts: the job's end
/// failed to write, every minute, and a restart that found the job
/// complete could not start. Here SQLite's limit is lowered to 1000
/// bytes, so the parts are 500.
#[test]
fn blobs_longer_than_sqlite_takes_are_stored_in_parts() {
    use rusqlite::limits::Limit;
    let conn = Connection::open_in_memory().expect("open");
    conn.execute_batch(SCHEMA).expect("schema");
    conn.set_limit(Limit::SQLITE_LIMIT_LENGTH, 1000)
        .expect("limit");
    let bytes = |n: usize, tag: u8| (0..n).map(|i| (i % 251) as u8 ^ tag).collect::<Vec<u8>>();
    let too_long = conn.execute(
        "INSERT INTO films(job_id, data) VALUES ('x', ?1)",
        [bytes(2500, 0)],
    );
    assert!(too_long.is_err(), "the limit holds for one value");
    let parts = |blob: &str| -> i64 {
        conn.query_row(
            "SELECT count(*) FROM blob_parts WHERE blob = ?1",
            [blob],
            |r| r.get(0),
        )
        .expect("count")
    };
    let fold = |film: Vec<u8>| Op::Fold {
        job_id: "j".into(),
        partial: StoredPartial {
            film,
            done: vec![1],
            summary: "{}".into(),
        },
        consumed: vec![],
    };
    apply(&conn, &Op::Job(Box::new(job_row("j")))).expect("job");
    for (n, in_parts) in [(4321, 8), (700, 1), (500, 0), (0, 0)] {
        apply(&conn, &fold(bytes(n, 1))).expect("fold");
        let read = Reader(&conn)
            .partial("j")
            .expect("read")
            .expect("a partial");
        assert_eq!(read.film, bytes(n, 1), "{n} bytes");
        assert_eq!(
            parts(PARTIAL),
            in_parts,
            "{n} bytes: old parts are replaced"
        );
    }
    // Job j's film, read as `Store::film` reads it.
    let film = || {
        let head: Vec<u8> = conn
            .query_row("SELECT data FROM films WHERE job_id = 'j'", [], |r| {
                r.get(0)
            })
            .expect("film");
        with_parts(&conn, "j", FILM, head).expect("parts")
    };
    apply(&conn, &fold(bytes(1200, 1))).expect("fold");
    apply(&conn, &completed("j", Some(bytes(2500, 3)))).expect("finish");
    assert_eq!(parts(PARTIAL), 0, "the partial went, parts and all");
    assert_eq!(parts(FILM), 4);
    assert_eq!(film(), bytes(2500, 3));
    // An end written again replaces the film (`INSERT OR REPLACE`), and
    // its parts with it.
    apply(&conn, &completed("j", Some(bytes(1100, 4)))).expect("finish again");
    assert_eq!(parts(FILM), 2);
    assert_eq!(film(), bytes(1100, 4));
}

#[tokio::test]
async fn another_renderer_drops_unfinished_units_and_voids_leases() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    let key1 = store.lease_key();
    let unit = |job: &str, u: u32| Op::Unit {
        job_id: job.into(),
        unit: u,
        data: vec![1, 2, 3],
        worker_id: None,
    };
    store
        .write(vec![
            Op::Job(Box::new(job_row("running"))),
            unit("running", 0),
            unit("running", 1),
            Op::Fold {
                job_id: "running".into(),
                partial: partial(1),
                consumed: vec![],
            },
            Op::Job(Box::new(JobRow {
                seq: 2,
                ..job_row("done")
            })),
            Op::Worker {
                id: "w_1".into(),
                name: "w".into(),
                slots: 2,
                registered_ms: 1,
            },
        ])
        .await
        .expect("write");
    store
        .write(vec![completed("done", Some(vec![7; 5]))])
        .await
        .expect("finish");
    store.close();
    drop(store);

    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("same renderer");
    assert_eq!(store.lease_key(), key1, "same renderer: same key");
    assert_eq!(unit_rows(&store), 2, "same renderer: units kept");
    assert!(store.partial("running").expect("partial").is_some());
    assert_eq!(
        store.load_workers().expect("workers"),
        vec![StoredWorker {
            id: "w_1".into(),
            name: "w".into(),
            slots: 2,
            left: false
        }],
        "same renderer: registrations kept"
    );
    store.close();
    drop(store);

    let store = Store::open(dir.path(), "r2", "l1", Durability::Process).expect("another renderer");
    assert_ne!(store.lease_key(), key1, "old leases must not verify");
    assert_eq!(unit_rows(&store), 0, "old units are not merged");
    assert_eq!(
        store.partial("running").expect("partial"),
        None,
        "nor are folded ones"
    );
    assert!(
        store.load_workers().expect("workers").is_empty(),
        "their ids were made under the old key"
    );
    let jobs = store.load().expect("load");
    assert_eq!(jobs.len(), 2, "the jobs themselves stay");
    let film_bytes: Vec<(&str, u64)> = jobs
        .iter()
        .map(|j| (j.row.id.as_str(), j.film_bytes))
        .collect();
    assert_eq!(
        film_bytes,
        [("running", 0), ("done", 5)],
        "what forgetting deletes"
    );
    assert_eq!(
        store.film("done").expect("film"),
        Some(vec![7; 5]),
        "a finished job keeps its image"
    );
    let key2 = store.lease_key();
    store.close();
    drop(store);
    let store = Store::open(dir.path(), "r2", "l1", Durability::Process).expect("reopen");
    assert_eq!(store.lease_key(), key2);
    // A folder from before renderer ids (the first upgrade): no
    // renderer recorded counts as another one.
    store
        .write(vec![unit("running", 0)])
        .await
        .expect("a unit of r2");
    store
        .with_read(|c| c.execute("DELETE FROM meta WHERE key = 'renderer'", []))
        .expect("forget the renderer");
    store.close();
    drop(store);
    let store =
        Store::open(dir.path(), "r2", "l1", Durability::Process).expect("unrecorded renderer");
    assert_eq!(unit_rows(&store), 0, "units of an unknown renderer");
    assert_ne!(store.lease_key(), key2);
}

/// Unit rows are numbers in the coordinator's layout: another layout
/// drops the completed units of unfinished jobs and voids leases, as
/// another renderer does. A folder that records the renderer alone was
/// written in [`UNRECORDED_LAYOUT`] (kept under it), and one written in
/// another layout records a renderer value that older versions, which
/// compare the renderer alone, take for another renderer's.
#[tokio::test]
async fn another_layout_drops_unfinished_units_as_another_renderer_does() {
    let dir = tempfile::tempdir().expect("tempdir");
    let open = |layout: &str| Store::open(dir.path(), "r1", layout, Durability::Process);
    let recorded = |s: &Store| -> String {
        s.with_read(|c| {
            c.query_row("SELECT value FROM meta WHERE key = 'renderer'", [], |r| {
                r.get::<_, Vec<u8>>(0)
            })
        })
        .map(|v| String::from_utf8_lossy(&v).into_owned())
        .expect("recorded")
    };
    let store = open(UNRECORDED_LAYOUT).expect("open");
    assert_eq!(recorded(&store), "r1", "as versions before layouts did");
    let key = store.lease_key();
    let unit0 = || Op::Unit {
        job_id: "running".into(),
        unit: 0,
        data: vec![1, 2, 3],
        worker_id: None,
    };
    store
        .write(vec![Op::Job(Box::new(job_row("running"))), unit0()])
        .await
        .expect("write");
    store.close();
    drop(store);

    let store = open(UNRECORDED_LAYOUT).expect("the first layout");
    assert_eq!(unit_rows(&store), 1, "written in the first layout: kept");
    assert_eq!(store.lease_key(), key);
    store.close();
    drop(store);

    let store = open("l2").expect("another layout");
    assert_eq!(unit_rows(&store), 0, "units of another layout are not read");
    assert_ne!(store.lease_key(), key, "old leases must not verify");
    assert_eq!(store.load().expect("load").len(), 1, "the job stays");
    assert_ne!(
        recorded(&store),
        "r1",
        "not r1's to a version that reads r1"
    );
    let key2 = store.lease_key();
    store.write(vec![unit0()]).await.expect("a unit in l2");
    store.close();
    drop(store);

    let store = open("l2").expect("reopen");
    assert_eq!(store.lease_key(), key2, "the new layout is recorded");
    assert_eq!(unit_rows(&store), 1);
    store.close();
    drop(store);
    // Back to the first layout: l2's units are not read either.
    let store = open(UNRECORDED_LAYOUT).expect("the first layout again");
    assert_eq!(unit_rows(&store), 0);
}

/// A fold, and a job's end, delete the rows they replace before writing
/// the partial or the film, so SQLite reuses those pages: the database
/// does not grow by the new blob (it grew by a partial at every fold,
/// 1.3 GB for the largest frame, on a volume that may be nearly full).
#[tokio::test]
async fn a_fold_and_an_end_reuse_the_pages_of_what_they_replace() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
    let pages = || -> i64 {
        store
            .with_read(|c| c.query_row("PRAGMA page_count", [], |r| r.get(0)))
            .expect("pages")
    };
    let rows = |from: u32| {
        (from..from + 32).map(|u| Op::Unit {
            job_id: "j".into(),
            unit: u,
            data: vec![u as u8; 32 << 10],
            worker_id: None,
        })
    };
    let mut ops = vec![Op::Job(Box::new(job_row("j")))];
    ops.extend(rows(0));
    store.write(ops).await.expect("rows");
    let before = pages();
    // A partial half the size of the rows it replaces (1 MiB).
    let fold = Op::Fold {
        job_id: "j".into(),
        partial: StoredPartial {
            film: vec![7; 512 << 10],
            done: vec![0xff; 4],
            summary: "{}".into(),
        },
        consumed: (0..32).collect(),
    };
    store.write(vec![fold]).await.expect("fold");
    assert!(
        pages() <= before,
        "{} pages after the fold, {before} before",
        pages()
    );
    // More rows, then the end: its film in the pages of the rows and the
    // partial.
    store.write(rows(32).collect()).await.expect("rows");
    let before = pages();
    store
        .write(vec![completed("j", Some(vec![9; 1 << 20]))])
        .await
        .expect("finish");
    assert!(
        pages() <= before,
        "{} pages after the end, {before} before",
        pages()
    );
    assert_eq!(unit_rows(&store), 0);
    assert_eq!(store.partial("j").expect("partial"), None);
    assert_eq!(store.film("j").expect("film"), Some(vec![9; 1 << 20]));
}
