//! Build script: the libtorch rpath of the roadrunner crate (the logic lives once, in
//! roadrunner/build_rpath.rs), so `rr-edge` finds libtorch without LD_LIBRARY_PATH.

include!("../roadrunner/build_rpath.rs");

fn main() {
    emit_rpath();
}
