//! Records the git commit the extension is built from (`HAPG_GIT_COMMIT`, empty outside a git
//! checkout), so that a run folder names the code that made it even when hapg is installed
//! with `pip install .` and the package no longer sits in the checkout.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    let text = String::from_utf8(out.stdout).ok()?;
    (out.status.success() && !text.trim().is_empty()).then(|| text.trim().to_string())
}

fn main() {
    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_default();
    println!("cargo:rustc-env=HAPG_GIT_COMMIT={commit}");
    // Built again when HEAD moves: a new commit, a checkout, a branch's ref.
    for path in ["HEAD", "packed-refs"] {
        if let Some(file) = git(&["rev-parse", "--git-path", path]) {
            println!("cargo:rerun-if-changed={file}");
        }
    }
    if let Some(head_ref) = git(&["symbolic-ref", "-q", "HEAD"]) {
        if let Some(file) = git(&["rev-parse", "--git-path", &head_ref]) {
            println!("cargo:rerun-if-changed={file}");
        }
    }
}
