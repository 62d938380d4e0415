// Embeds libtorch's directory as an rpath in every binary and test executable of this crate.
//
// torch-sys links libtorch dynamically but sets no rpath, so without this a binary fails to
// start with "libtorch_cpu.so: cannot open shared object file" unless `LD_LIBRARY_PATH` is set.
// torch-sys declares `links = "tch"` and prints `cargo:libtorch_lib=<dir>`, which cargo hands
// to direct dependents as `DEP_TCH_LIBTORCH_LIB`; that is why this crate names torch-sys itself.

fn emit_rpath() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    match std::env::var("DEP_TCH_LIBTORCH_LIB") {
        Ok(dir) if !dir.is_empty() => {
            // `rustc-link-arg` applies to every linked target of the package: lib tests,
            // integration tests, examples, benches and binaries.
            println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
        }
        _ => println!(
            "cargo:warning=DEP_TCH_LIBTORCH_LIB is not set (torch-sys on a platform without it?): \
             binaries will need LD_LIBRARY_PATH to find libtorch"
        ),
    }
}
