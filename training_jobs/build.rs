// The same rpath as the roadrunner crate (libtorch found without LD_LIBRARY_PATH); the logic
// lives in one place, roadrunner/build.rs.
include!("../roadrunner/build.rs");
