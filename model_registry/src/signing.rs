//! Ed25519 signing of the registry's documents and their verification, plus the hub's key file.
//!
//! Pure functions over files and bytes, with no database: the edge uses this module alone to
//! check a manifest against the hub's public key before it installs weights.
//!
//! A signed document is its JSON text (`manifest_json`, the exact bytes signed), the signature
//! (64 bytes, lowercase hex) and the signer's public key (32 bytes, lowercase hex). The signed
//! bytes are the document itself, with no prefix; its `format` field tells the document kinds
//! apart ([`crate::manifest::VERSION_MANIFEST_FORMAT`], [`crate::manifest::GATE_REPORT_FORMAT`]).

use std::fs::{self, File, OpenOptions};
use std::io::{self, Read, Write};
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

use ed25519_dalek::{Signature, Signer, SigningKey, VerifyingKey};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::manifest::{
    ASSIGNMENT_FORMAT, GATE_REPORT_FORMAT, GateReportManifest, ModelAssignment,
    VERSION_MANIFEST_FORMAT, VersionManifest,
};

/// Length of a signing key file: the 32-byte ed25519 seed, nothing else.
pub const SEED_LEN: usize = 32;

/// A JSON document with its ed25519 signature and the signer's public key.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SignedManifest {
    /// The document, exactly the bytes that were signed.
    pub manifest_json: String,
    /// The signature over `manifest_json`, 128 lowercase hex digits.
    pub signature_hex: String,
    /// The signer's ed25519 public key, 64 lowercase hex digits.
    pub public_key_hex: String,
}

/// A signed document other than the version manifest (the gate report), in the same envelope.
pub type SignedDocument = SignedManifest;

/// Why a key could not be loaded or a signed document did not verify.
#[derive(Debug, thiserror::Error)]
pub enum SigningError {
    /// The key file could not be read, created or written.
    #[error("signing key {path}: {source}")]
    KeyIo {
        /// The key file.
        path: PathBuf,
        /// The error.
        source: io::Error,
    },
    /// The key file exists but is not a 32-byte seed.
    #[error(
        "signing key {path}: {len} bytes, an ed25519 seed file holds exactly {SEED_LEN}: restore the hub's key file (deleting it makes a new key, and nothing signed before verifies with it)"
    )]
    KeyLength {
        /// The key file.
        path: PathBuf,
        /// Its length.
        len: u64,
    },
    /// A public key given as trusted is not 64 hex digits of a valid ed25519 point.
    #[error("trusted public key {key:?} is not an ed25519 public key (64 hex digits): {problem}")]
    BadTrustedKey {
        /// The key as given.
        key: String,
        /// What is wrong.
        problem: String,
    },
    /// The document was signed by another key than the trusted one.
    #[error(
        "document is signed by key {signer}, not by the trusted key {trusted}: it comes from another hub or was re-signed; do not install it"
    )]
    ForeignKey {
        /// The signer's key as the document names it.
        signer: String,
        /// The trusted key.
        trusted: String,
    },
    /// The signature field is not a well-formed signature.
    #[error("document signature is malformed ({problem}): the signed document is damaged")]
    BadSignature {
        /// What is wrong.
        problem: String,
    },
    /// The signature is well formed but does not match the document: the document (or the
    /// signature) was changed after signing.
    #[error("document does not match its signature: it was altered after signing; do not trust it")]
    Tampered,
    /// The signature verifies but the document is not what it should be (not JSON, wrong format,
    /// a key id other than the signer's).
    #[error("signed document is invalid: {problem}")]
    Content {
        /// What is wrong.
        problem: String,
    },
    /// A document could not be serialized for signing.
    #[error("cannot serialize the document to sign: {0}")]
    Serialize(#[from] serde_json::Error),
}

/// Loads the 32-byte ed25519 seed at `path`, or creates one (random, mode 0600, written to a
/// temporary file, fsynced, then linked into place so a concurrent creator never overwrites it).
pub fn load_or_create_signing_key(path: &Path) -> Result<SigningKey, SigningError> {
    let io_err = |source| SigningError::KeyIo {
        path: path.to_path_buf(),
        source,
    };
    match File::open(path) {
        Ok(file) => return read_seed(path, file),
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => return Err(io_err(e)),
    }
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let file_name = path.file_name().map_or_else(
        || "signing.key".into(),
        |n| n.to_string_lossy().into_owned(),
    );
    let tmp = dir.join(format!(".{file_name}.tmp-{}", std::process::id()));
    let mut seed = [0u8; SEED_LEN];
    rand::rng().fill_bytes(&mut seed);
    let key = SigningKey::from_bytes(&seed);
    seed.fill(0);
    let write_tmp = || -> io::Result<()> {
        let mut f = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(&tmp)?;
        f.write_all(key.as_bytes())?;
        f.sync_all()
    };
    write_tmp().map_err(|source| SigningError::KeyIo {
        path: tmp.clone(),
        source,
    })?;
    // A hard link, unlike a rename, fails when the name exists: two processes creating the key
    // at once end up using the same one.
    let linked = fs::hard_link(&tmp, path);
    let _ = fs::remove_file(&tmp);
    match linked {
        Ok(()) => {
            File::open(&dir)
                .and_then(|d| d.sync_all())
                .map_err(io_err)?;
            tracing::info!("created signing key {}", path.display());
            Ok(key)
        }
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {
            read_seed(path, File::open(path).map_err(io_err)?)
        }
        Err(e) => Err(io_err(e)),
    }
}

fn read_seed(path: &Path, mut file: File) -> Result<SigningKey, SigningError> {
    let io_err = |source| SigningError::KeyIo {
        path: path.to_path_buf(),
        source,
    };
    let meta = file.metadata().map_err(io_err)?;
    if meta.len() != SEED_LEN as u64 {
        return Err(SigningError::KeyLength {
            path: path.to_path_buf(),
            len: meta.len(),
        });
    }
    if meta.permissions().mode() & 0o077 != 0 {
        tracing::warn!(
            "signing key {} is readable by other users (mode {:o}): chmod 600 it",
            path.display(),
            meta.permissions().mode() & 0o777
        );
    }
    let mut seed = [0u8; SEED_LEN];
    file.read_exact(&mut seed).map_err(io_err)?;
    let key = SigningKey::from_bytes(&seed);
    seed.fill(0);
    Ok(key)
}

/// The key's public half as lowercase hex (64 digits): the registry's key id.
pub fn public_key_hex(key: &SigningKey) -> String {
    hex(key.verifying_key().as_bytes())
}

/// Serializes `doc` to compact JSON and signs those bytes.
pub fn sign_document<T: Serialize>(
    key: &SigningKey,
    doc: &T,
) -> Result<SignedManifest, SigningError> {
    let manifest_json = serde_json::to_string(doc)?;
    let signature = key.sign(manifest_json.as_bytes());
    Ok(SignedManifest {
        manifest_json,
        signature_hex: hex(&signature.to_bytes()),
        public_key_hex: public_key_hex(key),
    })
}

/// Checks that `doc` is signed by `trusted_public_key_hex` and unchanged since, and returns its
/// parsed JSON. A foreign signer, a malformed signature and an altered document are distinct
/// errors.
pub fn verify_signed(
    doc: &SignedManifest,
    trusted_public_key_hex: &str,
) -> Result<serde_json::Value, SigningError> {
    let trusted = parse_public_key(trusted_public_key_hex)?;
    let trusted_hex = hex(trusted.as_bytes());
    if !doc.public_key_hex.eq_ignore_ascii_case(&trusted_hex) {
        return Err(SigningError::ForeignKey {
            signer: doc.public_key_hex.clone(),
            trusted: trusted_hex,
        });
    }
    let sig_bytes =
        unhex(&doc.signature_hex).map_err(|problem| SigningError::BadSignature { problem })?;
    let sig_array: [u8; 64] =
        sig_bytes
            .as_slice()
            .try_into()
            .map_err(|_| SigningError::BadSignature {
                problem: format!("{} bytes, an ed25519 signature has 64", sig_bytes.len()),
            })?;
    let signature = Signature::from_bytes(&sig_array);
    trusted
        .verify_strict(doc.manifest_json.as_bytes(), &signature)
        .map_err(|_| SigningError::Tampered)?;
    serde_json::from_str(&doc.manifest_json).map_err(|e| SigningError::Content {
        problem: format!("not JSON: {e}"),
    })
}

/// [`verify_signed`], then parses the document as a [`VersionManifest`] and checks its format
/// and that its key id is the signer's.
pub fn verify_version_manifest(
    doc: &SignedManifest,
    trusted_public_key_hex: &str,
) -> Result<VersionManifest, SigningError> {
    let value = verify_signed(doc, trusted_public_key_hex)?;
    let manifest: VersionManifest =
        serde_json::from_value(value).map_err(|e| SigningError::Content {
            problem: format!("not a version manifest: {e}"),
        })?;
    check_format_and_key(
        &manifest.format,
        VERSION_MANIFEST_FORMAT,
        &manifest.key_id,
        doc,
    )?;
    Ok(manifest)
}

/// [`verify_signed`], then parses the document as a [`GateReportManifest`] and checks its format
/// and that its key id is the signer's.
pub fn verify_gate_report(
    doc: &SignedDocument,
    trusted_public_key_hex: &str,
) -> Result<GateReportManifest, SigningError> {
    let value = verify_signed(doc, trusted_public_key_hex)?;
    let report: GateReportManifest =
        serde_json::from_value(value).map_err(|e| SigningError::Content {
            problem: format!("not a gate report: {e}"),
        })?;
    check_format_and_key(&report.format, GATE_REPORT_FORMAT, &report.key_id, doc)?;
    Ok(report)
}

/// [`verify_signed`], then parses the document as a [`ModelAssignment`] and checks its format
/// and that its key id is the signer's.
pub fn verify_assignment(
    doc: &SignedDocument,
    trusted_public_key_hex: &str,
) -> Result<ModelAssignment, SigningError> {
    let value = verify_signed(doc, trusted_public_key_hex)?;
    let assignment: ModelAssignment =
        serde_json::from_value(value).map_err(|e| SigningError::Content {
            problem: format!("not a model assignment: {e}"),
        })?;
    check_format_and_key(
        &assignment.format,
        ASSIGNMENT_FORMAT,
        &assignment.key_id,
        doc,
    )?;
    Ok(assignment)
}

fn check_format_and_key(
    format: &str,
    expected: &str,
    key_id: &str,
    doc: &SignedManifest,
) -> Result<(), SigningError> {
    if format != expected {
        return Err(SigningError::Content {
            problem: format!("format {format:?}, expected {expected:?}"),
        });
    }
    if !key_id.eq_ignore_ascii_case(&doc.public_key_hex) {
        return Err(SigningError::Content {
            problem: format!(
                "key_id {key_id} differs from the signer {}",
                doc.public_key_hex
            ),
        });
    }
    Ok(())
}

fn parse_public_key(key_hex: &str) -> Result<VerifyingKey, SigningError> {
    let bad = |problem: String| SigningError::BadTrustedKey {
        key: key_hex.to_string(),
        problem,
    };
    let bytes = unhex(key_hex).map_err(bad)?;
    let array: [u8; 32] = bytes
        .as_slice()
        .try_into()
        .map_err(|_| bad(format!("{} bytes, expected 32", bytes.len())))?;
    VerifyingKey::from_bytes(&array).map_err(|e| bad(e.to_string()))
}

/// Lowercase hex of `bytes`.
pub fn hex(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(bytes.len() * 2);
    for &b in bytes {
        s.push(char::from(DIGITS[usize::from(b >> 4)]));
        s.push(char::from(DIGITS[usize::from(b & 0xf)]));
    }
    s
}

fn unhex(s: &str) -> Result<Vec<u8>, String> {
    if s.len() % 2 != 0 {
        return Err(format!("odd number of hex digits ({})", s.len()));
    }
    let digit = |c: u8| match c {
        b'0'..=b'9' => Ok(c - b'0'),
        b'a'..=b'f' => Ok(c - b'a' + 10),
        b'A'..=b'F' => Ok(c - b'A' + 10),
        _ => Err(format!("{:?} is not a hex digit", char::from(c))),
    };
    s.as_bytes()
        .chunks(2)
        .map(|pair| Ok(digit(pair[0])? << 4 | digit(pair[1])?))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::{ArtifactFile, Lineage, VersionId};

    fn key(seed: u8) -> SigningKey {
        SigningKey::from_bytes(&[seed; SEED_LEN])
    }

    fn manifest(key: &SigningKey) -> VersionManifest {
        VersionManifest {
            format: VERSION_MANIFEST_FORMAT.into(),
            version: VersionId(3),
            created_unix_s: 1_700_000_000,
            lineage: Lineage {
                dataset_snapshot: "6d9541e06869".into(),
                parent: Some(VersionId(2)),
                training_config: serde_json::json!({"steps": 6000}),
                code_version: "0.1.0 (abc123)".into(),
            },
            files: vec![ArtifactFile {
                name: "weights.safetensors".into(),
                sha256: "ab".repeat(32),
                bytes: 42,
            }],
            weights_sha256: "ab".repeat(32),
            metrics: serde_json::json!({"mse": 0.25}),
            key_id: public_key_hex(key),
        }
    }

    #[test]
    fn hex_round_trips() {
        let bytes: Vec<u8> = (0..=255).collect();
        assert_eq!(unhex(&hex(&bytes)), Ok(bytes));
        assert_eq!(hex(&[0x0f, 0xa0]), "0fa0");
        assert!(unhex("abc").is_err());
        assert!(unhex("zz").is_err());
    }

    #[test]
    fn signature_round_trip_returns_the_signed_manifest() {
        let k = key(7);
        let m = manifest(&k);
        let signed = sign_document(&k, &m).unwrap();
        assert_eq!(signed.signature_hex.len(), 128);
        assert_eq!(signed.public_key_hex, public_key_hex(&k));
        let value = verify_signed(&signed, &public_key_hex(&k)).unwrap();
        assert_eq!(value["version"], 3);
        assert_eq!(value["lineage"]["dataset_snapshot"], "6d9541e06869");
        let back = verify_version_manifest(&signed, &public_key_hex(&k)).unwrap();
        assert_eq!(back, m);
        // Upper-case hex names the same key.
        assert!(verify_signed(&signed, &public_key_hex(&k).to_uppercase()).is_ok());
    }

    #[test]
    fn manifest_json_keeps_the_declared_field_order() {
        let k = key(1);
        let signed = sign_document(&k, &manifest(&k)).unwrap();
        let order = [
            "\"format\"",
            "\"version\"",
            "\"created_unix_s\"",
            "\"lineage\"",
            "\"files\"",
            "\"weights_sha256\"",
            "\"metrics\"",
            "\"key_id\"",
        ];
        let positions: Vec<usize> = order
            .iter()
            .map(|f| signed.manifest_json.find(f).unwrap())
            .collect();
        assert!(positions.windows(2).all(|w| w[0] < w[1]), "{positions:?}");
    }

    #[test]
    fn assignments_verify_and_a_version_manifest_is_no_assignment() {
        let k = key(7);
        let a = ModelAssignment {
            format: ASSIGNMENT_FORMAT.into(),
            group: "canary".into(),
            production: Some(VersionId(2)),
            candidate: Some(VersionId(3)),
            audit_seq: 17,
            issued_unix_ms: 1_766_000_000_000,
            key_id: public_key_hex(&k),
        };
        let signed = sign_document(&k, &a).unwrap();
        assert_eq!(verify_assignment(&signed, &public_key_hex(&k)).unwrap(), a);
        let manifest = sign_document(&k, &manifest(&k)).unwrap();
        assert!(matches!(
            verify_assignment(&manifest, &public_key_hex(&k)),
            Err(SigningError::Content { .. })
        ));
        let mut forged = signed.clone();
        forged.manifest_json = forged
            .manifest_json
            .replace("\"audit_seq\":17", "\"audit_seq\":99");
        assert!(matches!(
            verify_assignment(&forged, &public_key_hex(&k)),
            Err(SigningError::Tampered)
        ));
        let other = key(8);
        assert!(matches!(
            verify_assignment(&sign_document(&other, &a).unwrap(), &public_key_hex(&k)),
            Err(SigningError::ForeignKey { .. })
        ));
    }

    #[test]
    fn tampered_manifest_is_refused() {
        let k = key(7);
        let mut signed = sign_document(&k, &manifest(&k)).unwrap();
        signed.manifest_json = signed.manifest_json.replace("\"bytes\":42", "\"bytes\":43");
        assert!(matches!(
            verify_signed(&signed, &public_key_hex(&k)),
            Err(SigningError::Tampered)
        ));
    }

    #[test]
    fn altered_signature_is_refused() {
        let k = key(7);
        let signed = sign_document(&k, &manifest(&k)).unwrap();
        let mut flipped = signed.clone();
        let first = if flipped.signature_hex.starts_with('0') {
            "1"
        } else {
            "0"
        };
        flipped.signature_hex.replace_range(0..1, first);
        assert!(matches!(
            verify_signed(&flipped, &public_key_hex(&k)),
            Err(SigningError::Tampered)
        ));
        let mut short = signed.clone();
        short.signature_hex.truncate(126);
        assert!(matches!(
            verify_signed(&short, &public_key_hex(&k)),
            Err(SigningError::BadSignature { .. })
        ));
        let mut not_hex = signed;
        not_hex.signature_hex.replace_range(0..1, "g");
        assert!(matches!(
            verify_signed(&not_hex, &public_key_hex(&k)),
            Err(SigningError::BadSignature { .. })
        ));
    }

    #[test]
    fn foreign_key_is_refused_even_with_a_valid_signature() {
        let hub = key(7);
        let other = key(8);
        let signed = sign_document(&other, &manifest(&other)).unwrap();
        // Valid under its own key...
        assert!(verify_signed(&signed, &public_key_hex(&other)).is_ok());
        // ...but not the trusted hub's.
        match verify_signed(&signed, &public_key_hex(&hub)) {
            Err(SigningError::ForeignKey { signer, trusted }) => {
                assert_eq!(signer, public_key_hex(&other));
                assert_eq!(trusted, public_key_hex(&hub));
            }
            other => panic!("expected ForeignKey, got {other:?}"),
        }
        // Claiming the hub's key does not help: the signature does not verify under it.
        let mut claimed = signed;
        claimed.public_key_hex = public_key_hex(&hub);
        assert!(matches!(
            verify_signed(&claimed, &public_key_hex(&hub)),
            Err(SigningError::Tampered)
        ));
    }

    #[test]
    fn a_gate_report_is_not_accepted_as_a_version_manifest() {
        let k = key(7);
        let report = GateReportManifest {
            format: GATE_REPORT_FORMAT.into(),
            version: VersionId(3),
            weights_sha256: "ab".repeat(32),
            validated: true,
            reason: "beats production".into(),
            created_unix_s: 1,
            report: serde_json::json!({}),
            key_id: public_key_hex(&k),
        };
        let signed = sign_document(&k, &report).unwrap();
        assert!(matches!(
            verify_version_manifest(&signed, &public_key_hex(&k)),
            Err(SigningError::Content { .. })
        ));
        assert_eq!(
            verify_gate_report(&signed, &public_key_hex(&k)).unwrap(),
            report
        );
    }

    #[test]
    fn bad_trusted_key_is_a_clear_error() {
        let k = key(7);
        let signed = sign_document(&k, &manifest(&k)).unwrap();
        assert!(matches!(
            verify_signed(&signed, "abcd"),
            Err(SigningError::BadTrustedKey { .. })
        ));
    }

    #[test]
    fn key_file_is_created_once_with_mode_0600_and_reloaded() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("signing.key");
        let created = load_or_create_signing_key(&path).unwrap();
        let meta = fs::metadata(&path).unwrap();
        assert_eq!(meta.len(), 32);
        assert_eq!(meta.permissions().mode() & 0o777, 0o600);
        let loaded = load_or_create_signing_key(&path).unwrap();
        assert_eq!(created.to_bytes(), loaded.to_bytes());
        assert_eq!(public_key_hex(&created).len(), 64);
        // No temporary file is left beside it.
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);
        // Two fresh keys differ (the seed is random).
        let other = load_or_create_signing_key(&dir.path().join("other.key")).unwrap();
        assert_ne!(other.to_bytes(), created.to_bytes());
    }

    #[test]
    fn wrong_length_key_file_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("signing.key");
        fs::write(&path, [1u8; 31]).unwrap();
        match load_or_create_signing_key(&path) {
            Err(SigningError::KeyLength { path: p, len }) => {
                assert_eq!(p, path);
                assert_eq!(len, 31);
            }
            other => panic!("expected KeyLength, got {other:?}"),
        }
        // The bad file is left as it was, never replaced by a new key.
        assert_eq!(fs::read(&path).unwrap(), vec![1u8; 31]);
        fs::write(&path, [1u8; 33]).unwrap();
        assert!(matches!(
            load_or_create_signing_key(&path),
            Err(SigningError::KeyLength { len: 33, .. })
        ));
    }
}
