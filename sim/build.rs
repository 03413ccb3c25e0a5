//! Names MuJoCo's library folder (`MUJOCO_DYNAMIC_LINK_DIR`, `.cache/mujoco-3.17.0/lib` from
//! `make mujoco`) as a run-time search path of the `abp-sim` binary, so
//! `target/release/abp-sim --world mujoco` started by hand, outside `make` and `cargo run`, finds
//! `libmujoco.so.3.17.0` without `LD_LIBRARY_PATH`. Only the binaries get it: the tests find the library
//! through the link abp-mujoco-world's build script puts in the target folder.

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Some(dir) = std::env::var_os("MUJOCO_DYNAMIC_LINK_DIR") {
        let dir = std::path::Path::new(&dir);
        // Cargo's `relative = true` makes it absolute; a relative one would resolve against the
        // caller's folder at run time, so it is left to LD_LIBRARY_PATH.
        if dir.is_absolute() {
            println!("cargo::rustc-link-arg-bins=-Wl,-rpath,{}", dir.display());
        }
    }
}
