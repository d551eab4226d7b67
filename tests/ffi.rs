//! The C ABI: the C and C++ examples (examples/c/minimal.c, examples/cpp/minimal.cpp) compiled
//! against include/codemapping.h and libcodemapping.so and run end to end (needs `cc` and `c++`).
//! The boundary's error handling (NULL pointers, bad options, bad keyframes, bad weights) is in
//! tests/bad_input.rs.

use std::path::PathBuf;
use std::process::Command;

/// Where cargo left libcodemapping.so: `target/<profile>/deps` (what `cargo test` builds; the test
/// binary lives there too), or `target/<profile>` (after `cargo build`).
fn library_dir() -> PathBuf {
    let deps = std::env::current_exe().unwrap().parent().unwrap().to_path_buf();
    let profile = deps.parent().unwrap().to_path_buf();
    if deps.join("libcodemapping.so").exists() {
        deps
    } else {
        profile
    }
}

/// Compiles `source` with `compiler` against the header and the library, runs it, and checks it
/// prints "ok".
fn build_and_run(compiler: &str, flags: &[&str], source: &str, name: &str) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let lib = library_dir();
    assert!(lib.join("libcodemapping.so").exists(), "libcodemapping.so not built in {}", lib.display());
    let exe = std::env::temp_dir().join(format!("codemapping-{name}-{}", std::process::id()));
    let build = Command::new(compiler)
        .args(flags)
        .args(["-Wall", "-Wextra", "-Werror", "-I"])
        .arg(root.join("include"))
        .arg(root.join(source))
        .arg("-L")
        .arg(&lib)
        .args(["-lcodemapping", "-lm", "-o"])
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| panic!("{compiler} is needed for this test (apt-get install gcc g++): {e}"));
    assert!(build.status.success(), "{compiler} failed:\n{}", String::from_utf8_lossy(&build.stderr));
    let run = Command::new(&exe).env("LD_LIBRARY_PATH", &lib).output().unwrap();
    let (out, err) = (String::from_utf8_lossy(&run.stdout), String::from_utf8_lossy(&run.stderr));
    assert!(run.status.success() && out.starts_with("ok"), "{source} failed:\n{out}\n{err}");
    std::fs::remove_file(&exe).ok();
}

#[test]
fn the_c_example_runs() {
    build_and_run("cc", &["-std=c99"], "examples/c/minimal.c", "minimal-c");
}

#[test]
fn the_cpp_example_runs() {
    build_and_run("c++", &["-std=c++17"], "examples/cpp/minimal.cpp", "minimal-cpp");
}
