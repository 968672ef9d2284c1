//! Repository policy, checked by `cargo xtask tidy` and by this crate's tests (so `cargo test`
//! enforces it): every Rust file opens with a `//!` doc, library crates never print to stdout or
//! stderr, no placeholder macros outside tests, every crate folder is named in
//! `docs/ARCHITECTURE.md`, and the layering holds: every normal dependency between workspace
//! crates that `cargo metadata` reports is one of [`ALLOWED_EDGES`] (the code map of
//! `docs/ARCHITECTURE.md` draws exactly these), and no crate of [`CANDLE_FREE`] depends on
//! candle.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

/// The normal (non-dev) dependencies between workspace crates that the design allows, as
/// `(dependent, dependency)`. `docs/ARCHITECTURE.md`'s code map lists the same edges.
pub const ALLOWED_EDGES: &[(&str, &str)] = &[
    ("apr-register", "apr-cloud"),
    ("apr-sim", "apr-cloud"),
    ("apr-aggregate", "apr-cloud"),
    ("apr-data", "apr-cloud"),
    ("apr-data", "apr-aggregate"),
    ("apr-data", "apr-register"),
    ("apr-sparse", "apr-cloud"),
    ("apr-backbone", "apr-cloud"),
    ("apr-backbone", "apr-sparse"),
    ("apr-decoder", "apr-cloud"),
    ("apr-decoder", "apr-sparse"),
    ("apr-decoder", "apr-backbone"),
    ("apr-model", "apr-cloud"),
    ("apr-model", "apr-register"),
    ("apr-model", "apr-aggregate"),
    ("apr-model", "apr-data"),
    ("apr-model", "apr-sparse"),
    ("apr-model", "apr-backbone"),
    ("apr-model", "apr-decoder"),
    ("apr-train", "apr-model"),
    ("apr-train", "apr-cloud"),
    ("apr-train", "apr-aggregate"),
    ("apr-train", "apr-data"),
    ("apr-train", "apr-sparse"),
    ("apr-train", "apr-backbone"),
    ("apr-train", "apr-decoder"),
    ("apr-cli", "apr-cloud"),
    ("apr-cli", "apr-register"),
    ("apr-cli", "apr-sim"),
    ("apr-cli", "apr-aggregate"),
    ("apr-cli", "apr-data"),
    ("apr-cli", "apr-sparse"),
    ("apr-cli", "apr-backbone"),
    ("apr-cli", "apr-model"),
    ("apr-cli", "apr-train"),
    ("apr-tests", "apr-cloud"),
    ("xtask", "apr-cloud"),
    ("xtask", "apr-data"),
];

/// The geometry, registration, simulator, data and aggregation crates: never candle.
pub const CANDLE_FREE: &[&str] = &[
    "apr-cloud",
    "apr-register",
    "apr-sim",
    "apr-data",
    "apr-aggregate",
];

/// Per workspace package of `metadata` (the JSON of `cargo metadata --no-deps`): its name, the
/// workspace crates it depends on normally (dev and build dependencies left out), and its normal
/// dependencies whose names start with `candle`.
fn normal_edges(metadata: &serde_json::Value) -> Vec<(String, Vec<String>, Vec<String>)> {
    let packages = metadata["packages"].as_array().cloned().unwrap_or_default();
    let members: Vec<&str> = packages.iter().filter_map(|p| p["name"].as_str()).collect();
    packages
        .iter()
        .map(|p| {
            let normal: Vec<&str> = p["dependencies"]
                .as_array()
                .into_iter()
                .flatten()
                .filter(|d| d["kind"].is_null())
                .filter_map(|d| d["name"].as_str())
                .collect();
            (
                p["name"].as_str().unwrap_or("?").to_string(),
                normal
                    .iter()
                    .filter(|d| members.contains(d))
                    .map(|d| d.to_string())
                    .collect(),
                normal
                    .iter()
                    .filter(|d| d.starts_with("candle"))
                    .map(|d| d.to_string())
                    .collect(),
            )
        })
        .collect()
}

/// Violations of the layering in `metadata` (the JSON of `cargo metadata --no-deps`).
pub fn layering_problems(metadata: &serde_json::Value) -> Vec<String> {
    let mut problems = Vec::new();
    for (name, deps, candle) in normal_edges(metadata) {
        for dep in &deps {
            if !ALLOWED_EDGES.contains(&(name.as_str(), dep.as_str())) {
                problems.push(format!(
                    "layering: {name} depends on {dep}, an edge not in tidy::ALLOWED_EDGES (and \
                     not drawn in docs/ARCHITECTURE.md)"
                ));
            }
        }
        if CANDLE_FREE.contains(&name.as_str()) {
            for dep in &candle {
                problems.push(format!(
                    "layering: {name} depends on {dep}; the geometry crates stay free of candle"
                ));
            }
        }
    }
    problems
}

/// The code map of `docs/ARCHITECTURE.md`: rows `| layer | crate | depends on | candle |`, the
/// crate's name first in its cell and the workspace crates it depends on listed, comma-separated,
/// in the third (`–` for none). Returns (crate, dependencies, candle) per row.
pub fn drawn_layers(architecture: &str) -> Vec<(String, Vec<String>, bool)> {
    let mut rows = Vec::new();
    for line in architecture.lines() {
        let cells: Vec<&str> = line
            .trim()
            .trim_matches('|')
            .split('|')
            .map(str::trim)
            .collect();
        let [layer, krate, deps, candle] = cells.as_slice() else {
            continue;
        };
        if layer.parse::<u32>().is_err() {
            continue;
        }
        let name = krate.split_whitespace().next().unwrap_or("").to_string();
        let deps = if *deps == "–" || deps.is_empty() {
            Vec::new()
        } else {
            deps.split(',').map(|d| d.trim().to_string()).collect()
        };
        rows.push((name, deps, *candle == "yes"));
    }
    rows
}

/// Differences between the drawn code map and `metadata`'s normal workspace edges (and its
/// candle column and the crates' actual candle dependencies).
pub fn drawing_problems(architecture: &str, metadata: &serde_json::Value) -> Vec<String> {
    let mut problems = Vec::new();
    let drawn = drawn_layers(architecture);
    for (name, mut actual, candle_deps) in normal_edges(metadata) {
        let candle = !candle_deps.is_empty();
        let Some((_, deps, drawn_candle)) = drawn.iter().find(|(n, _, _)| *n == name) else {
            problems.push(format!(
                "docs/ARCHITECTURE.md: `{name}` has no row in the code map's layer table"
            ));
            continue;
        };
        let mut deps = deps.clone();
        actual.sort();
        deps.sort();
        if actual != deps {
            problems.push(format!(
                "docs/ARCHITECTURE.md: the code map draws {name} → [{}], cargo metadata says [{}]",
                deps.join(", "),
                actual.join(", ")
            ));
        }
        if candle != *drawn_candle {
            problems.push(format!(
                "docs/ARCHITECTURE.md: the code map says {name} {} candle; it {}",
                if *drawn_candle { "uses" } else { "is free of" },
                if candle { "depends on it" } else { "does not" }
            ));
        }
    }
    problems
}

fn cargo_metadata(root: &Path) -> anyhow::Result<serde_json::Value> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
    let out = std::process::Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(root)
        .output()
        .context("running cargo metadata")?;
    if !out.status.success() {
        bail!(
            "cargo metadata failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    serde_json::from_slice(&out.stdout).context("parsing cargo metadata")
}

/// Runs every check and fails with the list of violations.
pub fn run(root: &Path) -> anyhow::Result<()> {
    let problems = check(root)?;
    if problems.is_empty() {
        println!("tidy: ok");
        Ok(())
    } else {
        for p in &problems {
            eprintln!("{p}");
        }
        bail!("{} tidy problem(s)", problems.len())
    }
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) -> anyhow::Result<()> {
    for entry in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let path = entry?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if path.is_dir() {
            if name != "target" && !name.starts_with('.') {
                rust_files(&path, out)?;
            }
        } else if name.ends_with(".rs") {
            out.push(path);
        }
    }
    Ok(())
}

/// Binaries may print; everything else is a library.
fn is_binary_source(rel: &str) -> bool {
    rel.starts_with("crates/apr-cli/")
        || rel.starts_with("xtask/")
        || rel.contains("/examples/")
        || rel.contains("/benches/")
        || rel.contains("/tests/")
        || rel.starts_with("tests/")
        || rel.ends_with("/main.rs")
        || rel.contains("/bin/")
}

/// The list of violations (empty when the tree is tidy).
pub fn check(root: &Path) -> anyhow::Result<Vec<String>> {
    let mut problems = Vec::new();
    let mut files = Vec::new();
    for top in ["crates", "xtask", "tests"] {
        let dir = root.join(top);
        if dir.is_dir() {
            rust_files(&dir, &mut files)?;
        }
    }
    let forbidden_print = ["println!(", "eprintln!(", "print!(", "eprint!(", "dbg!("];
    let placeholders = [concat!("todo", "!("), concat!("unimplemented", "!(")];
    for file in &files {
        let rel = file
            .strip_prefix(root)
            .unwrap_or(file)
            .to_string_lossy()
            .replace('\\', "/");
        let text = std::fs::read_to_string(file).with_context(|| format!("reading {rel}"))?;
        if !text.trim_start().starts_with("//!") {
            problems.push(format!("{rel}: does not start with a `//!` doc comment"));
        }
        // Library code ends at its test module; tests may print and use anything.
        let body = text.split("#[cfg(test)]").next().unwrap_or("");
        if !is_binary_source(&rel) {
            for (n, line) in body.lines().enumerate() {
                let code = line.split("//").next().unwrap_or("");
                if forbidden_print.iter().any(|m| code.contains(m)) {
                    problems.push(format!(
                        "{rel}:{}: library code prints; use `tracing`",
                        n + 1
                    ));
                }
            }
        }
        for (n, line) in body.lines().enumerate() {
            if placeholders.iter().any(|m| line.contains(m)) {
                problems.push(format!("{rel}:{}: placeholder macro", n + 1));
            }
        }
    }
    let arch = std::fs::read_to_string(root.join("docs/ARCHITECTURE.md")).unwrap_or_default();
    if let Ok(entries) = std::fs::read_dir(root.join("crates")) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if e.path().join("Cargo.toml").is_file() && !arch.contains(&format!("`{name}`")) {
                problems.push(format!(
                    "docs/ARCHITECTURE.md: crate `{name}` is not in the code map"
                ));
            }
        }
    }
    if root.join("Cargo.toml").is_file() && root.join("Cargo.lock").is_file() {
        let metadata = cargo_metadata(root)?;
        problems.extend(layering_problems(&metadata));
        problems.extend(drawing_problems(&arch, &metadata));
    }
    problems.sort();
    Ok(problems)
}

#[cfg(test)]
mod tests {
    #[test]
    fn repository_is_tidy() {
        let problems = super::check(&crate::project_root()).unwrap();
        assert!(
            problems.is_empty(),
            "tidy problems:\n{}",
            problems.join("\n")
        );
    }

    #[test]
    fn layering_catches_an_upward_edge_and_candle_in_a_geometry_crate() {
        let meta = serde_json::json!({ "packages": [
            { "name": "apr-cloud", "dependencies": [
                { "name": "apr-train", "kind": null },
                { "name": "candle-core", "kind": null },
                { "name": "apr-sim", "kind": "dev" },
            ]},
            { "name": "apr-train", "dependencies": [ { "name": "apr-cloud", "kind": null } ] },
            { "name": "apr-sim", "dependencies": [] },
        ]});
        let p = super::layering_problems(&meta);
        assert_eq!(p.len(), 2, "{p:?}");
        assert!(p[0].contains("apr-cloud depends on apr-train"), "{p:?}");
        assert!(p[1].contains("candle-core"), "{p:?}");
    }

    #[test]
    fn the_drawn_code_map_must_be_cargo_metadata() {
        let arch = "| layer | crate | depends on | candle |\n| --- | --- | --- | --- |\n\
                    | 0 | apr-cloud | – | no |\n| 1 | apr-sim (simulator) | apr-cloud | no |\n";
        let meta = |sim_deps: serde_json::Value| {
            serde_json::json!({ "packages": [
                { "name": "apr-cloud", "dependencies": [ { "name": "rayon", "kind": null } ] },
                { "name": "apr-sim", "dependencies": sim_deps },
            ]})
        };
        let ok = meta(serde_json::json!([
            { "name": "apr-cloud", "kind": null },
            { "name": "apr-cloud", "kind": "dev" },
        ]));
        assert!(super::drawing_problems(arch, &ok).is_empty());
        // An edge cargo has and the drawing lacks, and candle where the table says none.
        let bad = meta(serde_json::json!([
            { "name": "candle-core", "kind": null },
        ]));
        let p = super::drawing_problems(arch, &bad);
        assert_eq!(p.len(), 2, "{p:?}");
        assert!(
            p[0].contains("apr-sim → [apr-cloud], cargo metadata says []"),
            "{p:?}"
        );
        assert!(p[1].contains("apr-sim is free of candle"), "{p:?}");
        // A crate without a row.
        let extra =
            serde_json::json!({ "packages": [ { "name": "apr-new", "dependencies": [] } ] });
        assert!(super::drawing_problems(arch, &extra)[0].contains("`apr-new` has no row"));
    }

    #[test]
    fn check_catches_a_missing_header_and_a_library_print() {
        let dir = std::env::temp_dir().join(format!("apr-tidy-{}", std::process::id()));
        let lib = dir.join("crates/demo/src");
        std::fs::create_dir_all(&lib).unwrap();
        std::fs::write(dir.join("crates/demo/Cargo.toml"), "").unwrap();
        std::fs::write(lib.join("lib.rs"), "fn f() { println!(\"x\"); }\n").unwrap();
        let problems = super::check(&dir).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(problems.len(), 3, "{problems:?}");
    }
}
