//! Copper's `#[copper_runtime]` interns its log strings at compile time into an index it finds
//! through `LOG_INDEX_DIR`; the build's own output folder holds it.

fn main() {
    let out = std::env::var("OUT_DIR").expect("cargo sets OUT_DIR for build scripts");
    println!("cargo:rustc-env=LOG_INDEX_DIR={out}");
    println!("cargo:rerun-if-changed=front.ron");
    println!("cargo:rerun-if-changed=back.ron");
}
