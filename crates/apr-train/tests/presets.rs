//! Every preset in the workspace's `configs/` parses, validates and names itself after its file.

use apr_train::{ExperimentConfig, Method};

#[test]
fn every_preset_parses_and_validates() {
    let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs"));
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let c = ExperimentConfig::from_toml_str(&text, &path.display().to_string())
            .unwrap_or_else(|e| panic!("{e}"));
        c.validate()
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let stem = path.file_stem().unwrap().to_string_lossy().to_string();
        assert_eq!(
            c.name,
            stem,
            "{}: `name` should be the file name",
            path.display()
        );
        // The method is in the name: `fcgf-…` and `predator-…` train no decoder,
        // `fcgf-apr-{a,s}-…` and `predator-apr-a-…` do.
        let apr = stem.starts_with("fcgf-apr-") || stem.starts_with("predator-apr-");
        let predator = stem.starts_with("predator-");
        let want = match (predator, apr) {
            (false, false) => Method::Fcgf,
            (false, true) => Method::Apr,
            (true, false) => Method::Predator,
            (true, true) => Method::PredatorApr,
        };
        assert_eq!(c.model.method, want, "{stem}");
        if apr {
            let symmetric = stem.starts_with("fcgf-apr-s-");
            assert_eq!(
                c.decoder.architecture == apr_decoder::Architecture::Symmetric,
                symmetric,
                "{stem}"
            );
        }
        names.push(stem);
    }
    names.sort();
    for want in [
        "fcgf-kitti",
        "fcgf-apr-a-kitti",
        "fcgf-apr-s-kitti",
        "fcgf-synth",
        "fcgf-apr-a-synth",
        "fcgf-apr-s-synth",
        "predator-kitti",
        "predator-apr-a-kitti",
        "predator-synth",
        "predator-apr-a-synth",
    ] {
        assert!(
            names.iter().any(|n| n == want),
            "configs/{want}.toml is missing: {names:?}"
        );
    }
}

#[test]
fn the_kitti_presets_are_the_papers_settings() {
    let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs"));
    let read = |n: &str| {
        let p = dir.join(format!("{n}.toml"));
        ExperimentConfig::from_toml_str(&std::fs::read_to_string(&p).unwrap(), n).unwrap()
    };
    let a = read("fcgf-apr-a-kitti");
    let mut expected = ExperimentConfig {
        name: "fcgf-apr-a-kitti".into(),
        ..ExperimentConfig::default()
    };
    expected.data.apc_cache_dir = a.data.apc_cache_dir.clone();
    assert_eq!(a, expected, "the APR(a) KITTI preset is the default config");
    let f = read("fcgf-kitti");
    assert_eq!(f.model.encoder, a.model.encoder);
    assert_eq!(f.schedule, a.schedule);
    assert_eq!(f.optimiser, a.optimiser);
    let s = read("fcgf-apr-s-kitti");
    assert_eq!(s.decoder.symmetric.tr_channels, [128, 128, 128, 256]);
}
