//! Embeds the git revision of the checkout the binary is built from (`APR_GIT_REVISION`), so
//! that `apr --version` and every run folder's `git-revision` name the code that ran, wherever
//! the binary is started from.

use std::path::Path;
use std::process::Command;

fn main() {
    let manifest = std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| ".".to_string());
    let root = Path::new(&manifest).join("../..");
    let revision = Command::new("git")
        .args(["describe", "--always", "--dirty", "--abbrev=40"])
        .current_dir(&root)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown (not built from a git checkout)".to_string());
    println!("cargo:rustc-env=APR_GIT_REVISION={revision}");
    // Rebuild when the checked-out commit or the index (hence `-dirty`) changes.
    let git = root.join(".git");
    for p in ["HEAD", "index"] {
        let f = git.join(p);
        if f.exists() {
            println!("cargo:rerun-if-changed={}", f.display());
        }
    }
    if let Ok(head) = std::fs::read_to_string(git.join("HEAD"))
        && let Some(r) = head.strip_prefix("ref: ")
    {
        let f = git.join(r.trim());
        if f.exists() {
            println!("cargo:rerun-if-changed={}", f.display());
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}
