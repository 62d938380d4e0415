//! Build script: the same libtorch rpath as the roadrunner crate (the logic lives once, in
//! roadrunner/build_rpath.rs), and the git commit for the artifacts' code version.

include!("../roadrunner/build_rpath.rs");

fn main() {
    emit_rpath();
    // The commit goes into every model manifest (`code_version`); without git (a source
    // tarball) the manifest says "unknown".
    println!("cargo:rerun-if-changed=../.git/HEAD");
    println!("cargo:rerun-if-changed=../.git/logs/HEAD");
    let commit = std::process::Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty());
    if let Some(c) = commit {
        println!("cargo:rustc-env=RR_GIT_COMMIT={c}");
    }
}
