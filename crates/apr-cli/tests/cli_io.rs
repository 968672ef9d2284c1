//! End-to-end tests of the `apr` binary's `info` and `convert` commands: output on good files,
//! exit status 1 and a one-line error naming the file on bad ones.

use std::path::Path;
use std::process::{Command, Output};

use apr_cloud::PointCloud;
use apr_cloud::io;

fn apr(args: &[&Path]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_apr"))
        .args(args)
        .output()
        .expect("the apr binary runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn sample() -> PointCloud {
    let mut c = PointCloud::with_intensity(
        vec![[1.0, 2.0, 3.0], [-4.0, 0.5, 9.0], [f32::NAN, 0.0, 0.0]],
        vec![0.25, 0.75, 0.5],
    )
    .unwrap();
    c.set_ring(Some(vec![1, 2, 3])).unwrap();
    c
}

#[test]
fn info_prints_format_count_bounds_intensity_and_nan_count() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.pcd");
    io::write(&path, &sample()).unwrap();
    let out = apr(&[Path::new("info"), &path]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let s = text(&out.stdout);
    assert!(s.contains("format:     PCD"), "{s}");
    assert!(s.contains("points:     2"), "{s}");
    assert!(
        s.contains("x [-4.000, 1.000]  y [0.500, 2.000]  z [3.000, 9.000]"),
        "{s}"
    );
    assert!(s.contains("intensity:  [0.25, 0.75]"), "{s}");
    assert!(s.contains("attributes: intensity, ring"), "{s}");
    assert!(s.contains("non-finite: 1"), "{s}");
}

#[test]
fn convert_goes_between_every_pair_of_formats() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.ply");
    io::write(&src, &sample()).unwrap();
    for ext in ["bin", "pcd.bin", "ply", "pcd", "npy"] {
        let dst = dir.path().join(format!("out.{ext}"));
        let out = apr(&[Path::new("convert"), &src, &dst]);
        assert!(out.status.success(), "{ext}: {}", text(&out.stderr));
        let line = text(&out.stdout);
        assert_eq!(line.lines().count(), 1, "{line}");
        assert!(line.contains("2 points, 1 non-finite dropped"), "{line}");
        if ext == "bin" {
            assert!(line.contains("not stored: ring"), "{line}");
        }
        let back = io::read(&dst).unwrap();
        assert_eq!(
            back.positions(),
            &[[1.0, 2.0, 3.0], [-4.0, 0.5, 9.0]],
            "{ext}"
        );
        assert_eq!(back.intensity(), Some(&[0.25f32, 0.75][..]), "{ext}");
        // And back to PLY from every format.
        let again = dir
            .path()
            .join(format!("again-{}.ply", ext.replace('.', "-")));
        let out = apr(&[Path::new("convert"), &dst, &again]);
        assert!(out.status.success(), "{ext}: {}", text(&out.stderr));
        assert_eq!(io::read(&again).unwrap().positions(), back.positions());
    }
}

#[test]
fn malformed_files_exit_1_with_one_line_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let bad_bin = dir.path().join("bad.bin");
    std::fs::write(&bad_bin, [0u8; 17]).unwrap();
    let bad_ply = dir.path().join("bad.ply");
    std::fs::write(
        &bad_ply,
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
         property float z\nend_header\n1 2 3\n",
    )
    .unwrap();
    let out_ply = dir.path().join("out.ply");
    for (args, name, what) in [
        (
            vec![Path::new("info"), &bad_bin],
            "bad.bin",
            "multiple of the 16 bytes",
        ),
        (vec![Path::new("info"), &bad_ply], "bad.ply", "truncated"),
        (
            vec![Path::new("convert"), &bad_ply, &out_ply],
            "bad.ply",
            "truncated",
        ),
        (
            vec![Path::new("convert"), &bad_bin, Path::new("x.las")],
            "x.las",
            "unknown",
        ),
    ] {
        let out = apr(&args);
        assert_eq!(out.status.code(), Some(1), "{args:?}");
        let err = text(&out.stderr);
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(err.starts_with("error: "), "{err}");
        assert!(err.contains(name) && err.contains(what), "{err}");
    }
    assert!(!out_ply.exists(), "a failed conversion writes nothing");
    // A missing file: its cause is printed once, not once per layer of the error chain.
    let missing = dir.path().join("missing.bin");
    let err = text(&apr(&[Path::new("info"), &missing]).stderr);
    assert_eq!(err.matches("os error 2").count(), 1, "{err}");
    assert!(err.contains("missing.bin"), "{err}");
}

/// Options that would be silently wrong are refused: `apr view` writes PNG bytes only under a
/// `.png` name, and `apr register --features` cannot be combined with `--weights`.
#[test]
fn misleading_options_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = dir.path().join("a.bin");
    io::write(&cloud, &sample()).unwrap();
    let jpg = dir.path().join("view.jpg");
    let out = apr(&[Path::new("view"), &cloud, Path::new("--out"), &jpg]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("view.jpg") && err.contains("PNG"), "{err}");
    assert!(!jpg.exists());
    let png = dir.path().join("view.png");
    let out = apr(&[Path::new("view"), &cloud, Path::new("--out"), &png]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    let out = apr(&[
        Path::new("register"),
        &cloud,
        &cloud,
        Path::new("--features"),
        Path::new("fpfh"),
        Path::new("--weights"),
        Path::new("w.safetensors"),
    ]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--features") && err.contains("--weights"),
        "{err}"
    );
}

/// `apr completions SHELL` prints a script that knows the subcommands and their flags.
#[test]
fn completions_know_the_subcommands() {
    for shell in ["bash", "zsh", "fish"] {
        let out = apr(&[Path::new("completions"), Path::new(shell)]);
        assert!(out.status.success(), "{shell}: {}", text(&out.stderr));
        let script = text(&out.stdout);
        for word in ["demo", "eval", "train", "--heading-search", "--resume"] {
            assert!(script.contains(word), "{shell} lacks {word}");
        }
    }
    let out = apr(&[Path::new("completions"), Path::new("tcsh")]);
    assert_eq!(out.status.code(), Some(2));
}

/// Every command's help ends with examples, and the flags that parallel work has are the same
/// everywhere (`--threads`).
#[test]
fn every_command_has_examples_and_threads_where_it_works_in_parallel() {
    for cmd in [
        "info",
        "register",
        "convert",
        "distill",
        "aggregate",
        "convert-nuscenes",
        "train",
        "features",
        "bench",
        "synth",
        "view",
        "eval",
        "demo",
    ] {
        let out = apr(&[Path::new(cmd), Path::new("--help")]);
        let help = text(&out.stdout);
        assert!(help.contains("Examples:\n  apr "), "{cmd}: {help}");
        let parallel = !matches!(cmd, "info" | "convert" | "convert-nuscenes" | "view");
        // `bench` has its flags on its subcommands.
        let flags = if cmd == "bench" {
            text(&apr(&[Path::new(cmd), Path::new("train-step"), Path::new("--help")]).stdout)
        } else {
            help.clone()
        };
        assert_eq!(flags.contains("--threads"), parallel, "{cmd}");
        assert!(
            !help.contains("../shared") && !help.contains(" [1]"),
            "{cmd}: {help}"
        );
    }
}

/// Two 3-point clouds are no registration problem: `apr register` says so (exit 1) instead of
/// printing a confident transform, with either estimator.
#[test]
fn register_refuses_to_invent_a_pose() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.bin");
    let b = dir.path().join("b.bin");
    let tri = |dx: f32| PointCloud::new(vec![[dx, 0.0, 0.0], [dx + 1.0, 0.0, 0.0], [dx, 1.0, 0.0]]);
    io::write(&a, &tri(0.0)).unwrap();
    io::write(&b, &tri(5.0)).unwrap();
    for estimator in ["graph", "ransac"] {
        let out = apr(&[
            Path::new("register"),
            &a,
            &b,
            Path::new("--estimator"),
            Path::new(estimator),
        ]);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{}{err}", text(&out.stdout));
        assert!(
            err.contains("support no pose")
                || err.contains("no hypothesis")
                || err.contains("degenerate rigid fit"),
            "{estimator}: {err}"
        );
        assert!(!text(&out.stdout).contains("target_from_source"));
    }
}
