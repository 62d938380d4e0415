//! Build script: the same libtorch rpath as the roadrunner crate (the logic lives once, in
//! roadrunner/build_rpath.rs).

include!("../roadrunner/build_rpath.rs");
