//! Build script: the libtorch rpath (the logic lives once, in roadrunner/build_rpath.rs). The hub
//! itself runs no network, but it links libtorch through rr-edge, and without the rpath its
//! binary and tests fail to start ("libtorch_cpu.so: cannot open shared object file").

include!("../roadrunner/build_rpath.rs");

fn main() {
    emit_rpath();
}
