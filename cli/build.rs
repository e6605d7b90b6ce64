//! With the `learner` feature, gives the binaries and tests a run path to the libtorch
//! folder that `scripts/setup` made, as `learner/build.rs` does for the learner's own tests
//! (torch-sys's link arguments do not reach dependents' binaries). Without it there is
//! nothing to find: `equibridge-sim` links no libtorch.
fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if std::env::var_os("CARGO_FEATURE_LEARNER").is_none() {
        return;
    }
    if let Ok(dir) = std::env::var("LIBTORCH") {
        let lib = std::path::Path::new(&dir).join("lib");
        let lib = lib.canonicalize().unwrap_or(lib);
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    }
}
