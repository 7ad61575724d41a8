//! Records the git commit the extension is built from (`HAPG_GIT_COMMIT`, empty outside a git
//! checkout of hapg itself), so that a run folder names the code that made it even when hapg
//! is installed with `pip install .` and the package no longer sits in the checkout.

use std::path::{Path, PathBuf};
use std::process::Command;

/// `git ARGS` in the crate's folder, trimmed; None if git fails or prints nothing.
fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .args(args)
        .current_dir(dir)
        .output()
        .ok()?;
    let text = String::from_utf8(out.stdout).ok()?;
    (out.status.success() && !text.trim().is_empty()).then(|| text.trim().to_string())
}

fn main() {
    let crate_dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("set by cargo"));
    // Only the checkout whose top is this crate's folder: a copy of the sources unpacked
    // inside another repository (a packaging one, say) must not take that repository's commit.
    let top = git(&crate_dir, &["rev-parse", "--show-toplevel"]).map(PathBuf::from);
    let ours = match (
        top.and_then(|t| t.canonicalize().ok()),
        crate_dir.canonicalize(),
    ) {
        (Some(top), Ok(dir)) => top == dir,
        _ => false,
    };
    let commit = if ours {
        git(&crate_dir, &["rev-parse", "HEAD"]).unwrap_or_default()
    } else {
        String::new()
    };
    println!("cargo:rustc-env=HAPG_GIT_COMMIT={commit}");
    if !ours {
        return;
    }
    // Built again when HEAD moves. logs/HEAD changes with every commit, checkout and reset,
    // wherever the branch's ref is kept (loose or packed); HEAD itself when the branch changes.
    // Only files that exist are named: cargo takes a missing one as changed on every build.
    let mut watched = vec![
        "HEAD".to_string(),
        "logs/HEAD".to_string(),
        "packed-refs".into(),
    ];
    if let Some(head_ref) = git(&crate_dir, &["symbolic-ref", "-q", "HEAD"]) {
        watched.push(head_ref);
    }
    for name in watched {
        // An absolute path (git 2.31 and later), or one relative to the crate's folder.
        let file = git(
            &crate_dir,
            &["rev-parse", "--path-format=absolute", "--git-path", &name],
        )
        .map(PathBuf::from)
        .or_else(|| {
            git(&crate_dir, &["rev-parse", "--git-path", &name]).map(|p| crate_dir.join(p))
        });
        if let Some(file) = file.filter(|f| f.exists()) {
            println!("cargo:rerun-if-changed={}", file.display());
        }
    }
}
