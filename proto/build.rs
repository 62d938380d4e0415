//! Compiles `proto/**/*.proto` with protox (pure Rust, no system `protoc`) and generates prost code.

use std::path::{Path, PathBuf};

fn collect_protos(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_dir() {
            collect_protos(&path, out)?;
        } else if path.extension().is_some_and(|e| e == "proto") {
            out.push(path);
        }
    }
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from("proto");
    println!("cargo:rerun-if-changed={}", root.display());
    let mut files = Vec::new();
    collect_protos(&root, &mut files)?;
    files.sort();

    // The descriptor set keeps every transitive import (google/protobuf/timestamp.proto included)
    // because MCAP schema records must be self-contained.
    let fds = protox::compile(&files, [&root])?;
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let bytes = prost::Message::encode_to_vec(&fds);
    std::fs::write(out_dir.join("file_descriptor_set.bin"), bytes)?;

    let mut config = prost_build::Config::new();
    config.enable_type_names();
    config.compile_fds(fds)?;
    Ok(())
}
