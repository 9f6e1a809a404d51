//! Finds the MuJoCo library mujoco-rs links against and records it as an rpath, so the tests,
//! examples and `apf-sim-mujoco` run without `LD_LIBRARY_PATH`.
//!
//! The directory is `MUJOCO_DYNAMIC_LINK_DIR` (the workspace's `.cargo/config.toml` sets it to
//! `<workspace>/.venv/mujoco/lib`, which `tools/scripts/setup.sh` fills), else that default.
//! Binaries of other crates that link this one (the `apf` multi-call binary) get the directory
//! as `DEP_APF_MUJOCO_LIBDIR` in their own build script and add the same rpath there.

use std::path::PathBuf;

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    println!("cargo::rerun-if-changed=build.rs");
    let dir = match std::env::var_os("MUJOCO_DYNAMIC_LINK_DIR") {
        Some(d) => PathBuf::from(d),
        None => {
            let manifest = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap());
            manifest.join("../../.venv/mujoco/lib")
        }
    };
    let dir = dir.canonicalize().unwrap_or(dir);
    if !dir.join("libmujoco.so").exists() {
        println!(
            "cargo::warning=no libmujoco.so in {} (MUJOCO_DYNAMIC_LINK_DIR): run tools/scripts/setup.sh",
            dir.display()
        );
    }
    let arg = format!("-Wl,-rpath,{}", dir.display());
    // Every target of this package that links (tests, examples, the binary).
    println!("cargo::rustc-link-arg={arg}");
    println!("cargo::metadata=libdir={}", dir.display());
}
