//! Build script shared by every crate that links libtorch (`build = "../build/link_libtorch.rs"`).
//!
//! torch-sys links `libtorch_cuda` only "as needed", and since no Rust symbol
//! references it the linker drops it: the binary then silently runs on the CPU
//! even where a GPU exists (tch issue #980). We force it in, and add an rpath to
//! the libtorch folder (and the wheel's NCCL folder) so that binaries and test
//! executables start without `LD_LIBRARY_PATH`.
use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        // doc-only builds of torch-sys export no folder
        return;
    };
    let lib = PathBuf::from(lib);
    let lib = lib.canonicalize().unwrap_or(lib);
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    // NCCL of the same wheel, opened at run time by data-parallel training
    // (scripts/setup.sh names it libnccl.so there).
    let nccl = lib.join("../../nvidia/nccl/lib");
    if let Ok(nccl) = nccl.canonicalize() {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", nccl.display());
    }
    if lib.join("libtorch_cuda.so").exists() {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-L{}", lib.display());
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
