//! The content-addressed blob store: `blobs/sha256/<ab>/<sha256>`, read-only files that appear
//! under their final name only once complete and durable (temporary file in `tmp/`, fsync,
//! rename, fsync of the directories).

use std::fs::{self, File, OpenOptions};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use sha2::{Digest, Sha256};

use crate::error::RegistryError;
use crate::signing::hex;

const COPY_BUF: usize = 1 << 20;

/// True when `s` is 64 lowercase hex digits (a blob name).
pub fn is_sha256_hex(s: &str) -> bool {
    s.len() == 64
        && s.bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

/// SHA-256 (lowercase hex) and length of the file at `path`.
pub fn hash_file(path: &Path) -> io::Result<(String, u64)> {
    let mut file = File::open(path)?;
    hash_reader(&mut file, &mut io::sink())
}

/// Copies `reader` into `writer`, returning the SHA-256 (hex) and length of what was copied.
fn hash_reader(reader: &mut impl Read, writer: &mut impl Write) -> io::Result<(String, u64)> {
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; COPY_BUF];
    let mut total = 0u64;
    loop {
        let n = match reader.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        hasher.update(&buf[..n]);
        writer.write_all(&buf[..n])?;
        total += n as u64;
    }
    Ok((hex(&hasher.finalize()), total))
}

fn io_at(path: &Path) -> impl FnOnce(io::Error) -> RegistryError + '_ {
    move |source| RegistryError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// fsyncs a directory so that the names created or renamed in it are durable.
pub fn sync_dir(dir: &Path) -> Result<(), RegistryError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io_at(dir))
}

/// The blob store of one registry directory.
#[derive(Debug)]
pub struct BlobStore {
    root: PathBuf,
    tmp: PathBuf,
    next_tmp: AtomicU64,
}

impl BlobStore {
    /// Opens (creating) `blobs_root` and `tmp_dir`, deleting everything left in `tmp_dir`. The
    /// caller holds the registry's exclusive lock, so nothing in `tmp_dir` is still being written.
    pub fn open(blobs_root: PathBuf, tmp_dir: PathBuf) -> Result<Self, RegistryError> {
        fs::create_dir_all(&blobs_root).map_err(io_at(&blobs_root))?;
        fs::create_dir_all(&tmp_dir).map_err(io_at(&tmp_dir))?;
        // The directories may be new: make their names durable before any blob relies on them.
        for dir in blobs_root.ancestors().skip(1).take(2) {
            sync_dir(dir)?;
        }
        let mut removed = 0usize;
        for entry in fs::read_dir(&tmp_dir).map_err(io_at(&tmp_dir))? {
            let entry = entry.map_err(io_at(&tmp_dir))?;
            let path = entry.path();
            let result = if entry.file_type().map_err(io_at(&path))?.is_dir() {
                fs::remove_dir_all(&path)
            } else {
                fs::remove_file(&path)
            };
            result.map_err(io_at(&path))?;
            removed += 1;
        }
        if removed > 0 {
            tracing::info!(
                "removed {removed} unfinished temporary file(s) from {}",
                tmp_dir.display()
            );
            sync_dir(&tmp_dir)?;
        }
        Ok(Self {
            root: blobs_root,
            tmp: tmp_dir,
            next_tmp: AtomicU64::new(0),
        })
    }

    /// Where the blob named `sha256` lives (whether or not it exists). `sha256` must be a
    /// valid blob name ([`is_sha256_hex`]); callers check names that come from records.
    pub fn path(&self, sha256: &str) -> PathBuf {
        self.root
            .join(sha256.get(..2).unwrap_or_default())
            .join(sha256)
    }

    /// A fresh temporary path under `tmp/`.
    pub fn temp_path(&self, what: &str) -> PathBuf {
        let n = self.next_tmp.fetch_add(1, Ordering::Relaxed);
        self.tmp
            .join(format!("{}-{n}.{what}.tmp", std::process::id()))
    }

    /// Stores a copy of the file at `src`; returns its SHA-256 and length. The hash is of the
    /// bytes copied, so a file changing under the copy cannot be stored under a wrong name.
    /// With `expected`, bytes that hash otherwise are refused before anything is stored.
    pub fn store_file(
        &self,
        src: &Path,
        expected: Option<&str>,
    ) -> Result<(String, u64), RegistryError> {
        let mut input = File::open(src).map_err(io_at(src))?;
        let tmp = self.temp_path("blob");
        let result = (|| {
            let mut out = create_new(&tmp)?;
            let (sha, bytes) =
                hash_reader(&mut input, &mut out).map_err(|source| RegistryError::Io {
                    path: src.to_path_buf(),
                    source,
                })?;
            if let Some(expected) = expected.filter(|e| *e != sha) {
                return Err(RegistryError::WeightsHashMismatch {
                    path: src.to_path_buf(),
                    expected: expected.to_string(),
                    actual: sha,
                });
            }
            finish_temp(out, &tmp)?;
            self.commit(&tmp, &sha)?;
            Ok((sha, bytes))
        })();
        if result.is_err() {
            let _ = fs::remove_file(&tmp);
        }
        result
    }

    /// Stores `bytes`; returns their SHA-256 and length.
    pub fn store_bytes(&self, bytes: &[u8]) -> Result<(String, u64), RegistryError> {
        let tmp = self.temp_path("blob");
        let result = (|| {
            let mut out = create_new(&tmp)?;
            let (sha, len) = hash_reader(&mut &bytes[..], &mut out).map_err(io_at(&tmp))?;
            finish_temp(out, &tmp)?;
            self.commit(&tmp, &sha)?;
            Ok((sha, len))
        })();
        if result.is_err() {
            let _ = fs::remove_file(&tmp);
        }
        result
    }

    /// Moves the complete, fsynced temporary file `tmp` to the blob `sha256`. An intact blob of
    /// the same name is kept (identical bytes are stored once); a damaged one is replaced.
    fn commit(&self, tmp: &Path, sha256: &str) -> Result<(), RegistryError> {
        let dest = self.path(sha256);
        let shard = dest.parent().unwrap_or(&self.root).to_path_buf();
        fs::create_dir_all(&shard).map_err(io_at(&shard))?;
        match hash_file(&dest) {
            Ok((existing, _)) if existing == sha256 => {
                fs::remove_file(tmp).map_err(io_at(tmp))?;
                // The blob may come from a process that died before its directory fsync.
                File::open(&dest)
                    .and_then(|f| f.sync_all())
                    .map_err(io_at(&dest))?;
            }
            Ok((existing, _)) => {
                tracing::warn!(
                    "blob {} was damaged (hashes to {existing}); replacing it",
                    dest.display()
                );
                fs::rename(tmp, &dest).map_err(io_at(&dest))?;
            }
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                fs::rename(tmp, &dest).map_err(io_at(&dest))?;
            }
            Err(e) => return Err(io_at(&dest)(e)),
        }
        sync_dir(&shard)?;
        sync_dir(&self.root)
    }

    /// Checks that the blob `sha256` exists, has `bytes` bytes and hashes to its name.
    pub fn check(&self, sha256: &str, bytes: u64) -> Result<(), RegistryError> {
        let path = self.path(sha256);
        let bad = |problem: String| RegistryError::BadBlob {
            path: path.clone(),
            problem,
        };
        if !is_sha256_hex(sha256) {
            return Err(bad(format!("{sha256:?} is not a sha256 name")));
        }
        let (actual, len) = match hash_file(&path) {
            Ok(v) => v,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Err(bad("missing".into())),
            Err(e) => return Err(bad(format!("unreadable: {e}"))),
        };
        if len != bytes {
            return Err(bad(format!("{len} bytes, the manifest says {bytes}")));
        }
        if actual != sha256 {
            return Err(bad(format!("content hashes to {actual}")));
        }
        Ok(())
    }

    /// Copies the blob `sha256` to `dest` (temporary file beside it, fsync, rename), checking
    /// that the bytes copied hash to the name.
    pub fn copy_out(&self, sha256: &str, dest: &Path) -> Result<u64, RegistryError> {
        let src = self.path(sha256);
        let dir = dest.parent().unwrap_or(Path::new("."));
        let name = dest
            .file_name()
            .map_or_else(|| "file".into(), |n| n.to_string_lossy().into_owned());
        let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
        let result = (|| {
            let mut input = File::open(&src).map_err(io_at(&src))?;
            let mut out = create_new(&tmp)?;
            let (actual, len) = hash_reader(&mut input, &mut out).map_err(io_at(&src))?;
            if actual != sha256 {
                return Err(RegistryError::BadBlob {
                    path: src.clone(),
                    problem: format!("content hashes to {actual}"),
                });
            }
            out.sync_all().map_err(io_at(&tmp))?;
            drop(out);
            fs::rename(&tmp, dest).map_err(io_at(dest))?;
            Ok(len)
        })();
        if result.is_err() {
            let _ = fs::remove_file(&tmp);
        }
        result
    }

    /// Every file under the blob root: `(name, path)`; `name` is `None` for a file that is not
    /// a blob (wrong name or shard).
    pub fn list(&self) -> Result<Vec<(Option<String>, PathBuf)>, RegistryError> {
        let mut out = Vec::new();
        for shard in fs::read_dir(&self.root).map_err(io_at(&self.root))? {
            let shard = shard.map_err(io_at(&self.root))?;
            let shard_path = shard.path();
            if !shard.file_type().map_err(io_at(&shard_path))?.is_dir() {
                out.push((None, shard_path));
                continue;
            }
            let shard_name = shard.file_name().to_string_lossy().into_owned();
            for entry in fs::read_dir(&shard_path).map_err(io_at(&shard_path))? {
                let entry = entry.map_err(io_at(&shard_path))?;
                let name = entry.file_name().to_string_lossy().into_owned();
                let ok = is_sha256_hex(&name) && name[..2] == shard_name;
                out.push((ok.then_some(name), entry.path()));
            }
        }
        out.sort_by(|a, b| a.1.cmp(&b.1));
        Ok(out)
    }
}

fn create_new(path: &Path) -> Result<File, RegistryError> {
    OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(io_at(path))
}

/// fsyncs the temporary file and makes it read-only before it is renamed into place.
fn finish_temp(mut out: File, tmp: &Path) -> Result<(), RegistryError> {
    out.flush().map_err(io_at(tmp))?;
    out.sync_all().map_err(io_at(tmp))?;
    let mut perms = out.metadata().map_err(io_at(tmp))?.permissions();
    perms.set_readonly(true);
    fs::set_permissions(tmp, perms).map_err(io_at(tmp))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_bytes_are_stored_once_and_read_only() {
        let dir = tempfile::tempdir().unwrap();
        let store = BlobStore::open(dir.path().join("blobs"), dir.path().join("tmp")).unwrap();
        let (a, len) = store.store_bytes(b"hello").unwrap();
        let (b, _) = store.store_bytes(b"hello").unwrap();
        assert_eq!(a, b);
        assert_eq!(len, 5);
        assert_eq!(
            a,
            "2cf24dba5fb0a30e26e83b2ac5b9e29e1b161e5c1fa7425e73043362938b9824"
        );
        let path = store.path(&a);
        assert!(path.ends_with(format!("2c/{a}")));
        assert!(fs::metadata(&path).unwrap().permissions().readonly());
        assert_eq!(store.list().unwrap(), vec![(Some(a.clone()), path)]);
        assert_eq!(fs::read_dir(dir.path().join("tmp")).unwrap().count(), 0);
        store.check(&a, 5).unwrap();
        assert!(store.check(&a, 6).is_err());
    }

    #[test]
    fn a_damaged_blob_is_replaced_when_the_same_bytes_come_again() {
        let dir = tempfile::tempdir().unwrap();
        let store = BlobStore::open(dir.path().join("blobs"), dir.path().join("tmp")).unwrap();
        let (sha, _) = store.store_bytes(b"weights").unwrap();
        let path = store.path(&sha);
        let mut perms = fs::metadata(&path).unwrap().permissions();
        #[allow(clippy::permissions_set_readonly_false)]
        perms.set_readonly(false);
        fs::set_permissions(&path, perms).unwrap();
        fs::write(&path, b"weighty").unwrap();
        assert!(matches!(
            store.check(&sha, 7),
            Err(RegistryError::BadBlob { .. })
        ));
        store.store_bytes(b"weights").unwrap();
        store.check(&sha, 7).unwrap();
    }

    #[test]
    fn open_empties_tmp() {
        let dir = tempfile::tempdir().unwrap();
        let tmp = dir.path().join("tmp");
        fs::create_dir_all(tmp.join("sub")).unwrap();
        fs::write(tmp.join("1-0.blob.tmp"), b"half").unwrap();
        BlobStore::open(dir.path().join("blobs"), tmp.clone()).unwrap();
        assert_eq!(fs::read_dir(&tmp).unwrap().count(), 0);
    }
}
