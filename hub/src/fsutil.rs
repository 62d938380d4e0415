//! Durable file operations the store is built from: every one either completes or leaves the
//! old state, and every completed one is on disk (file and directory entry) when it returns.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use sha2::{Digest, Sha256};

/// Marks temporary files; [`crate::store::Store::open`] deletes every file whose name has it.
pub(crate) const TEMP_MARK: &str = ".tmp-";

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A file operation that failed: what, on which path, and the OS error.
#[derive(Debug)]
pub(crate) struct IoFailure {
    pub action: &'static str,
    pub path: PathBuf,
    pub source: io::Error,
}

pub(crate) type IoResult<T> = Result<T, IoFailure>;

pub(crate) fn ctx(
    action: &'static str,
    path: &Path,
) -> impl FnOnce(io::Error) -> IoFailure + use<> {
    let path = path.to_path_buf();
    move |source| IoFailure {
        action,
        path,
        source,
    }
}

/// The directory a path lives in (`.` for a bare name).
pub(crate) fn parent(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Makes a directory entry change (create, rename, delete) durable.
pub(crate) fn sync_dir(dir: &Path) -> IoResult<()> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(ctx("fsync directory", dir))
}

/// Creates `dir` and any missing parents, fsyncing each parent whose entries changed, so the
/// directory survives a power loss once this returns.
pub(crate) fn ensure_dir(dir: &Path) -> IoResult<()> {
    if dir.is_dir() {
        return Ok(());
    }
    ensure_dir(parent(dir))?;
    match fs::create_dir(dir) {
        Ok(()) => {}
        // Another task of this hub created it first; that is the same outcome.
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists && dir.is_dir() => return Ok(()),
        Err(e) => return Err(ctx("create directory", dir)(e)),
    }
    sync_dir(parent(dir))
}

/// A name beside `path` that no other writer uses and that [`TEMP_MARK`] marks as temporary.
pub(crate) fn temp_beside(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    name.push(format!("{TEMP_MARK}{}-{n}", std::process::id()));
    parent(path).join(name)
}

/// Writes `bytes` to `path` through a temporary file, fsync and rename, then fsyncs the
/// directory: readers see the old content or the new one, never a mix.
pub(crate) fn write_atomically(path: &Path, bytes: &[u8]) -> IoResult<()> {
    let tmp = temp_beside(path);
    let result = (|| {
        let mut f = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
            .map_err(ctx("create", &tmp))?;
        f.write_all(bytes).map_err(ctx("write", &tmp))?;
        f.sync_all().map_err(ctx("fsync", &tmp))?;
        fs::rename(&tmp, path).map_err(ctx("rename into place", path))?;
        sync_dir(parent(path))
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Appends one line to a log and fsyncs it; the directory is fsynced when the log is new.
pub(crate) fn append_line(path: &Path, line: &str) -> IoResult<()> {
    let existed = path.exists();
    let mut f = OpenOptions::new()
        .append(true)
        .create(true)
        .open(path)
        .map_err(ctx("open log", path))?;
    let mut buf = String::with_capacity(line.len() + 1);
    buf.push_str(line);
    buf.push('\n');
    // One write call: with O_APPEND the line lands whole after whatever is there.
    f.write_all(buf.as_bytes())
        .map_err(ctx("append to", path))?;
    f.sync_data().map_err(ctx("fsync", path))?;
    if !existed {
        sync_dir(parent(path))?;
    }
    Ok(())
}

/// Cuts a log back to its last complete line (a crash during an append can leave half a
/// line); returns the bytes removed.
pub(crate) fn truncate_torn_tail(path: &Path) -> IoResult<u64> {
    let bytes = match fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(ctx("read", path)(e)),
    };
    if bytes.is_empty() || bytes.ends_with(b"\n") {
        return Ok(0);
    }
    let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    let f = OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(ctx("open", path))?;
    f.set_len(keep as u64).map_err(ctx("truncate", path))?;
    f.sync_all().map_err(ctx("fsync", path))?;
    Ok((bytes.len() - keep) as u64)
}

/// Deletes a file; a file that is already gone is fine.
pub(crate) fn remove_if_exists(path: &Path) -> IoResult<bool> {
    match fs::remove_file(path) {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(false),
        Err(e) => Err(ctx("delete", path)(e)),
    }
}

/// sha256 of a file (lowercase hex) and its length.
pub(crate) fn hash_file(path: &Path) -> IoResult<(String, u64)> {
    let mut file = File::open(path).map_err(ctx("open", path))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut len = 0u64;
    loop {
        let n = file.read(&mut buf).map_err(ctx("read", path))?;
        if n == 0 {
            break;
        }
        len += n as u64;
        hasher.update(&buf[..n]);
    }
    Ok((hex(&hasher.finalize()), len))
}

/// Lowercase hex of `bytes`.
pub(crate) fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    bytes.iter().fold(String::with_capacity(64), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

/// Entries of a directory, sorted by name; a missing directory has none.
pub(crate) fn list_dir(dir: &Path) -> IoResult<Vec<(String, PathBuf)>> {
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(ctx("list directory", dir)(e)),
    };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(ctx("list directory", dir))?;
        // Names that are not UTF-8 are not the store's; the callers report them by path.
        let name = entry.file_name().to_string_lossy().into_owned();
        out.push((name, entry.path()));
    }
    out.sort();
    Ok(out)
}

/// Milliseconds since the Unix epoch.
pub(crate) fn now_unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn a_torn_log_line_is_cut_and_whole_lines_stay() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("x.jsonl");
        append_line(&log, "{\"a\":1}").unwrap();
        append_line(&log, "{\"a\":2}").unwrap();
        assert_eq!(truncate_torn_tail(&log).unwrap(), 0);
        let mut f = OpenOptions::new().append(true).open(&log).unwrap();
        f.write_all(b"{\"a\":").unwrap();
        assert_eq!(truncate_torn_tail(&log).unwrap(), 5);
        assert_eq!(fs::read_to_string(&log).unwrap(), "{\"a\":1}\n{\"a\":2}\n");
        assert_eq!(truncate_torn_tail(&dir.path().join("missing")).unwrap(), 0);
    }

    #[test]
    fn atomic_writes_leave_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a/b/c");
        ensure_dir(parent(&p)).unwrap();
        write_atomically(&p, b"one").unwrap();
        write_atomically(&p, b"two").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two");
        assert_eq!(list_dir(parent(&p)).unwrap().len(), 1);
        let (sha, len) = hash_file(&p).unwrap();
        // sha256("two")
        assert_eq!(
            sha,
            "3fc4ccfe745870e2c0d99f71f30ff0656c8dedd41cc1d7d3d376b0dbe685e2f3"
        );
        assert_eq!(len, 3);
    }
}
