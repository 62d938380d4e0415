//! Build script: embeds libtorch's directory as an rpath (see build_rpath.rs).

include!("build_rpath.rs");

fn main() {
    emit_rpath();
}
