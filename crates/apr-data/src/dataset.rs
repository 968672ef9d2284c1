//! [`Dataset`]: a dataset root, its layout, and how sequence names map to folders.
//!
//! | layout | sequence folder | poses |
//! |---|---|---|
//! | KITTI odometry / SemanticKITTI / synthetic (`apr synth`) | `ROOT/sequences/NN/` | `poses.txt` + `calib.txt` (or `ROOT/poses/NN.txt`) |
//! | nuScenes converted (the APR reference's layout, `apr convert-nuscenes`) | `ROOT/{train,val,test}/sequences/<log>/` | `poses.npy` (LiDAR, KITTI axes) |
//!
//! KITTI sequence names are two-digit (`08`); pair lists may write them as integers (`8`, as
//! the published LoKITTI list does) and [`Dataset::canonical_name`] maps both to the folder.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{Error, PoseSource, Result, Sequence, SequenceOptions};

/// The on-disk layout of a dataset root.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// `ROOT/sequences/NN/{velodyne, poses.txt, calib.txt, times.txt}` (+ `ROOT/poses/NN.txt`).
    Kitti,
    /// `ROOT/<split>/sequences/<log>/{velodyne, poses.npy}`.
    NuscenesConverted,
}

/// A dataset root with its layout and the options sequences are opened with.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    layout: Layout,
    options: SequenceOptions,
}

const NUSCENES_SPLITS: [&str; 3] = ["train", "val", "test"];

impl Dataset {
    /// A dataset in `layout` at `root`. For [`Layout::NuscenesConverted`] the pose source is
    /// forced to [`PoseSource::StoredLidar`].
    pub fn new(root: impl Into<PathBuf>, layout: Layout, mut options: SequenceOptions) -> Self {
        if layout == Layout::NuscenesConverted {
            options.pose_source = PoseSource::StoredLidar;
        }
        Dataset {
            root: root.into(),
            layout,
            options,
        }
    }

    /// A KITTI-layout dataset.
    pub fn kitti(root: impl Into<PathBuf>, options: SequenceOptions) -> Self {
        Dataset::new(root, Layout::Kitti, options)
    }

    /// The layout of `root`, from what is on disk: `sequences/` ⇒ KITTI, `<split>/sequences/`
    /// ⇒ converted nuScenes.
    pub fn detect_layout(root: &Path) -> Result<Layout> {
        if root.join("sequences").is_dir() {
            return Ok(Layout::Kitti);
        }
        if NUSCENES_SPLITS
            .iter()
            .any(|s| root.join(s).join("sequences").is_dir())
        {
            return Ok(Layout::NuscenesConverted);
        }
        Err(Error::Missing {
            path: root.to_path_buf(),
            what: "dataset layout (`sequences/` or `{train,val,test}/sequences/`)",
        })
    }

    /// Opens `root` with the detected layout.
    pub fn detect(root: impl Into<PathBuf>, options: SequenceOptions) -> Result<Self> {
        let root = root.into();
        let layout = Dataset::detect_layout(&root)?;
        Ok(Dataset::new(root, layout, options))
    }

    /// The root folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The layout.
    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// The options sequences are opened with.
    pub fn options(&self) -> &SequenceOptions {
        &self.options
    }

    /// The folder name of a sequence: KITTI integers become two digits (`8` → `08`).
    pub fn canonical_name(&self, name: &str) -> String {
        match self.layout {
            Layout::Kitti => match name.parse::<u32>() {
                Ok(n) => format!("{n:02}"),
                Err(_) => name.to_string(),
            },
            Layout::NuscenesConverted => name.to_string(),
        }
    }

    /// The name pair lists use: KITTI folders as plain integers (`08` → `8`, as LoKITTI).
    pub fn list_name(&self, name: &str) -> String {
        match self.layout {
            Layout::Kitti => match name.parse::<u32>() {
                Ok(n) => n.to_string(),
                Err(_) => name.to_string(),
            },
            Layout::NuscenesConverted => name.to_string(),
        }
    }

    /// The folder of sequence `name` (it may not exist).
    pub fn sequence_dir(&self, name: &str) -> PathBuf {
        let name = self.canonical_name(name);
        match self.layout {
            Layout::Kitti => self.root.join("sequences").join(name),
            Layout::NuscenesConverted => NUSCENES_SPLITS
                .iter()
                .map(|s| self.root.join(s).join("sequences").join(&name))
                .find(|p| p.is_dir())
                .unwrap_or_else(|| self.root.join("*").join("sequences").join(name)),
        }
    }

    /// Whether sequence `name` has a folder.
    pub fn has_sequence(&self, name: &str) -> bool {
        self.sequence_dir(name).is_dir()
    }

    /// Opens sequence `name`.
    pub fn open(&self, name: &str) -> Result<Sequence> {
        let canonical = self.canonical_name(name);
        let dir = self.sequence_dir(&canonical);
        if !dir.is_dir() {
            return Err(Error::Missing {
                path: dir,
                what: "sequence folder",
            });
        }
        let odometry = self.root.join("poses").join(format!("{canonical}.txt"));
        Sequence::open_kitti_layout(
            &canonical,
            &dir,
            Some(odometry.as_path()).filter(|_| self.layout == Layout::Kitti),
            &self.options,
        )
    }

    /// The sequences present under the root, sorted (for converted nuScenes: of every split).
    pub fn sequences(&self) -> Result<Vec<String>> {
        let dirs: Vec<PathBuf> = match self.layout {
            Layout::Kitti => vec![self.root.join("sequences")],
            Layout::NuscenesConverted => NUSCENES_SPLITS
                .iter()
                .map(|s| self.root.join(s).join("sequences"))
                .filter(|p| p.is_dir())
                .collect(),
        };
        let mut names = Vec::new();
        for d in dirs {
            for e in std::fs::read_dir(&d).map_err(|e| Error::io(&d, e))? {
                let e = e.map_err(|e| Error::io(&d, e))?;
                if e.path().is_dir() {
                    names.push(e.file_name().to_string_lossy().to_string());
                }
            }
        }
        names.sort();
        Ok(names)
    }

    /// The sequences of one split folder of a converted nuScenes root.
    pub fn nuscenes_split(&self, split: &str) -> Result<Vec<String>> {
        let d = self.root.join(split).join("sequences");
        let mut names = Vec::new();
        for e in std::fs::read_dir(&d).map_err(|e| Error::io(&d, e))? {
            let e = e.map_err(|e| Error::io(&d, e))?;
            if e.path().is_dir() {
                names.push(e.file_name().to_string_lossy().to_string());
            }
        }
        names.sort();
        Ok(names)
    }
}

/// Which part of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// Training sequences.
    Train,
    /// Validation sequences.
    Val,
    /// Test sequences.
    Test,
}

impl Split {
    /// `train`, `val` or `test`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

impl std::str::FromStr for Split {
    type Err = Error;

    fn from_str(s: &str) -> Result<Split> {
        match s {
            "train" => Ok(Split::Train),
            "val" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            _ => Err(Error::invalid("split", s, "expected train, val or test")),
        }
    }
}

/// The sequences of each split.
///
/// Default: KITTI odometry as FCGF, Predator and APR use it (`config/{train,val,test}_kitti.txt`):
/// train 00–05, val 06–07, test 08–10 (docs/REFERENCES.md, the KITTI splits row).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Splits {
    /// Training sequence names.
    pub train: Vec<String>,
    /// Validation sequence names.
    pub val: Vec<String>,
    /// Test sequence names.
    pub test: Vec<String>,
}

impl Default for Splits {
    fn default() -> Self {
        let names = |r: std::ops::RangeInclusive<u32>| r.map(|n| format!("{n:02}")).collect();
        Splits {
            train: names(0..=5),
            val: names(6..=7),
            test: names(8..=10),
        }
    }
}

impl Splits {
    /// The sequences of `split`.
    pub fn get(&self, split: Split) -> &[String] {
        match split {
            Split::Train => &self.train,
            Split::Val => &self.val,
            Split::Test => &self.test,
        }
    }

    /// The splits of a converted nuScenes root: each split folder's logs.
    pub fn from_nuscenes_converted(dataset: &Dataset) -> Result<Splits> {
        let get = |s: &str| -> Result<Vec<String>> {
            if dataset.root().join(s).join("sequences").is_dir() {
                dataset.nuscenes_split(s)
            } else {
                Ok(Vec::new())
            }
        };
        Ok(Splits {
            train: get("train")?,
            val: get("val")?,
            test: get("test")?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_splits_are_the_references() {
        let s = Splits::default();
        assert_eq!(s.train, ["00", "01", "02", "03", "04", "05"]);
        assert_eq!(s.get(Split::Val), ["06", "07"]);
        assert_eq!(s.get(Split::Test), ["08", "09", "10"]);
        assert!("dev".parse::<Split>().is_err());
    }

    #[test]
    fn kitti_names_normalise_both_ways() {
        let d = Dataset::kitti("/nowhere", SequenceOptions::default());
        assert_eq!(d.canonical_name("8"), "08");
        assert_eq!(d.canonical_name("08"), "08");
        assert_eq!(d.list_name("08"), "8");
        assert_eq!(d.canonical_name("city"), "city");
        assert!(matches!(d.open("8"), Err(Error::Missing { .. })));
        let e = d.open("8").unwrap_err().to_string();
        assert!(e.contains("sequences/08"), "{e}");
    }
}
