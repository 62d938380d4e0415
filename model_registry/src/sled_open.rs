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

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

/// The suffix sled gives a snapshot until it has been written completely.
const UNFINISHED_SNAPSHOT_SUFFIX: &str = ".generating";

/// Opens (or creates) the sled database in `path`, first deleting the unfinished snapshots a
/// killed process left. Returns the unfinished snapshots it deleted with the database.
pub fn open_after_crash(path: &Path) -> sled::Result<(sled::Db, Vec<PathBuf>)> {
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
}
