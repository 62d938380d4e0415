//! Opening a sled database that a killed process left behind (the registry and the hub's
//! catalogue both open theirs through [`open_after_crash`]).
//!
//! sled 0.34 writes a snapshot as `snap.<lsn>.generating`, fsyncs it and renames it to
//! `snap.<lsn>`; the rename is the commit. But when it opens a database it picks the
//! lexicographically last `snap.*` file, `.generating` ones included, so a process killed
//! while writing one leaves a database that refuses to open with "Read corrupted data"
//! (spacejam/sled#1527). A `.generating` file is by construction never a committed snapshot:
//! the previous snapshot it would have replaced is still there, and the log after it replays.
//! So those files are deleted before sled opens, under sled's own lock, so that no running
//! process is writing the one deleted.
//!
//! sled also releases its lock late: dropping the last `Db` handle signals its flusher thread
//! to stop but does not join it, and the `flock` goes only when that thread exits
//! (spacejam/sled#1289). A reopen right after a drop in the same process (a service
//! restarted in place, a durability test) can therefore find the lock still held for a few
//! milliseconds. [`open_after_crash`] waits up to [`LOCK_WAIT`] for it before it reports the
//! lock as held.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The suffix sled gives a snapshot until it has been written completely.
const UNFINISHED_SNAPSHOT_SUFFIX: &str = ".generating";

/// How long an open waits for a lock that a just-dropped handle's flusher thread still holds.
pub const LOCK_WAIT: Duration = Duration::from_secs(2);

/// The pause between tries while the lock is held.
const LOCK_RETRY_INTERVAL: Duration = Duration::from_millis(10);

/// Opens (or creates) the sled database in `path`, first deleting the unfinished snapshots a
/// killed process left. Returns the unfinished snapshots it deleted with the database.
/// A held lock is waited for up to [`LOCK_WAIT`]; after that sled's "could not acquire lock"
/// error is returned, as when another process has the database open.
pub fn open_after_crash(path: &Path) -> sled::Result<(sled::Db, Vec<PathBuf>)> {
    open_waiting_for_lock(path, LOCK_WAIT)
}

/// [`open_after_crash`] with a chosen wait for the lock.
fn open_waiting_for_lock(path: &Path, wait: Duration) -> sled::Result<(sled::Db, Vec<PathBuf>)> {
    let deadline = Instant::now() + wait;
    loop {
        match open_once(path) {
            Err(e) if is_lock_held(&e) && Instant::now() < deadline => {
                std::thread::sleep(LOCK_RETRY_INTERVAL);
            }
            other => return other,
        }
    }
}

/// Whether `e` is sled's report that another handle holds the database's lock. sled wraps
/// the `flock` error in an `io::Error` of kind `Other` whose text is all that names it.
fn is_lock_held(e: &sled::Error) -> bool {
    match e {
        sled::Error::Io(io) => {
            io.kind() == io::ErrorKind::WouldBlock
                || io.to_string().contains("could not acquire lock")
        }
        _ => false,
    }
}

/// One try: delete unfinished snapshots if the lock is free, then open.
fn open_once(path: &Path) -> sled::Result<(sled::Db, Vec<PathBuf>)> {
    let removed = remove_unfinished_snapshots(path)?;
    for file in &removed {
        tracing::warn!(
            "removed {}, a snapshot a killed process never finished (the database reopens \
             from the previous snapshot and its log)",
            file.display()
        );
    }
    let db = sled::Config::new().path(path).open()?;
    Ok((db, removed))
}

/// Deletes the `snap.*.generating` files in `path` when no process holds the database open;
/// deletes nothing when one does (sled's open then reports the held lock).
fn remove_unfinished_snapshots(path: &Path) -> io::Result<Vec<PathBuf>> {
    // sled locks its `db` file with flock(LOCK_EX) (fs2); this is the same lock.
    let lock_file = match fs::OpenOptions::new().read(true).open(path.join("db")) {
        Ok(file) => file,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    if rustix::fs::flock(
        &lock_file,
        rustix::fs::FlockOperation::NonBlockingLockExclusive,
    )
    .is_err()
    {
        return Ok(Vec::new());
    }
    let mut removed = Vec::new();
    for entry in fs::read_dir(path)? {
        let entry = entry?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with("snap.") && name.ends_with(UNFINISHED_SNAPSHOT_SUFFIX) {
            fs::remove_file(entry.path())?;
            removed.push(entry.path());
        }
    }
    if !removed.is_empty() {
        fs::File::open(path)?.sync_all()?;
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_db(path: &Path, n: u32) {
        let db = sled::Config::new().path(path).open().unwrap();
        for i in 0..n {
            db.insert(i.to_be_bytes(), format!("value {i}").as_bytes())
                .unwrap();
        }
        db.flush().unwrap();
    }

    #[test]
    fn a_killed_snapshot_write_no_longer_blocks_the_database() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("db.sled");
        write_db(&path, 500);
        // What a SIGKILL in write_snapshot leaves: the unfinished file sorts after the
        // committed snapshot.
        let unfinished = path.join("snap.FFFFFFFFFFFFFFFF.generating");
        fs::write(&unfinished, b"").unwrap();

        let plain = sled::Config::new().path(&path).open();
        assert!(
            matches!(plain, Err(sled::Error::Corruption { .. })),
            "sled itself refuses this database, which is what the workaround is for"
        );

        let (db, removed) = open_after_crash(&path).unwrap();
        assert_eq!(removed, vec![unfinished.clone()]);
        assert!(!unfinished.exists());
        assert_eq!(db.len(), 500);
        assert_eq!(
            db.get(499u32.to_be_bytes()).unwrap().as_deref(),
            Some(b"value 499".as_slice())
        );
    }

    #[test]
    fn an_open_database_keeps_its_files_and_reports_the_lock() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("db.sled");
        let (db, removed) = open_after_crash(&path).unwrap();
        assert!(removed.is_empty());
        db.insert(b"k", b"v").unwrap();
        db.flush().unwrap();
        let in_motion = path.join("snap.FFFFFFFFFFFFFFFF.generating");
        fs::write(&in_motion, b"being written").unwrap();
        // The lock is held (by this process's other handle), so nothing is deleted.
        assert!(remove_unfinished_snapshots(&path).unwrap().is_empty());
        assert!(in_motion.exists());
    }

    #[test]
    fn a_reopen_waits_for_a_lock_that_is_being_released() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("db.sled");
        write_db(&path, 3);
        let held = sled::Config::new().path(&path).open().unwrap();
        // The handle goes away 150 ms after the reopen starts, as a flusher thread that
        // exits late would release it.
        let releaser = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(150));
            drop(held);
        });
        let start = Instant::now();
        let (db, _) = open_waiting_for_lock(&path, Duration::from_secs(10)).unwrap();
        let waited = start.elapsed();
        releaser.join().unwrap();
        assert!(
            waited >= Duration::from_millis(140),
            "opened after {waited:?}"
        );
        assert_eq!(db.len(), 3);
    }

    #[test]
    fn a_lock_held_past_the_wait_is_reported_as_held() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("db.sled");
        let _held = sled::Config::new().path(&path).open().unwrap();
        let start = Instant::now();
        let err = open_waiting_for_lock(&path, Duration::from_millis(100)).unwrap_err();
        let waited = start.elapsed();
        assert!(is_lock_held(&err), "{err:?}");
        assert!(err.to_string().contains("could not acquire lock"), "{err}");
        assert!(
            waited >= Duration::from_millis(100),
            "gave up after {waited:?}"
        );
        assert!(waited < Duration::from_secs(5), "gave up after {waited:?}");
        // Other errors are not retried: a file where the directory should be fails at once.
        let file = dir.path().join("not-a-dir");
        fs::write(&file, b"x").unwrap();
        let start = Instant::now();
        let err = open_waiting_for_lock(&file, Duration::from_secs(10)).unwrap_err();
        assert!(!is_lock_held(&err), "{err:?}");
        assert!(start.elapsed() < Duration::from_secs(5));
    }
}
