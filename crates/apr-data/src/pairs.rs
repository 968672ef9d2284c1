//! Pair lists: CSV files `sequence,t0,t1` (frame ids) with `#` header comments that record how
//! the list was made.
//!
//! ```text
//! # apr pair list
//! # dataset: kitti /data/kitti (poses: semantic-kitti)
//! # rule: apr d1=5 d2=20 psi=3 alpha=10 …
//! sequence,t0,t1
//! 8,381,422
//! ```
//!
//! Reading is strict: the first non-comment line must be the header `sequence,t0,t1`, every row
//! has exactly three fields, frame ids are non-negative integers and a pair names two different
//! frames; each error names the file and line. [`check_pairs`] checks a list against a dataset
//! root and reports which sequences and frames are missing (the published LoKITTI list needs
//! KITTI 08–10).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::{Dataset, Error, Result};

/// One pair: a sequence name and two frame ids (file numbers).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Pair {
    /// Sequence name as the list spells it (`8`, `08`, or a nuScenes log name).
    pub sequence: String,
    /// Frame id of the source.
    pub t0: u64,
    /// Frame id of the target.
    pub t1: u64,
}

/// A pair list with its header comments.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PairList {
    /// Comment lines without the leading `#` and one space.
    pub comments: Vec<String>,
    /// The pairs, in file order.
    pub pairs: Vec<Pair>,
    /// The 1-based line of each pair in the file it was read from (empty for built lists).
    pub lines: Vec<usize>,
}

/// The header line.
pub const HEADER: &str = "sequence,t0,t1";

impl PairList {
    /// A list of `pairs` with `comments`.
    pub fn new(comments: Vec<String>, pairs: Vec<Pair>) -> Self {
        PairList {
            comments,
            pairs,
            lines: Vec::new(),
        }
    }

    /// Parses CSV text; `path` names the input in errors.
    pub fn parse(text: &str, path: &Path) -> Result<PairList> {
        let mut list = PairList::default();
        let mut header_seen = false;
        for (i, raw) in text.lines().enumerate() {
            let line_no = i + 1;
            let line = raw.trim();
            if line.is_empty() {
                continue;
            }
            if let Some(c) = line.strip_prefix('#') {
                list.comments
                    .push(c.strip_prefix(' ').unwrap_or(c).to_string());
                continue;
            }
            if !header_seen {
                if line.replace(' ', "") != HEADER {
                    return Err(Error::parse(
                        path,
                        line_no,
                        format!("expected the header `{HEADER}`, found `{line}`"),
                    ));
                }
                header_seen = true;
                continue;
            }
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            if fields.len() != 3 {
                return Err(Error::parse(
                    path,
                    line_no,
                    format!("expected 3 fields `sequence,t0,t1`, found {}", fields.len()),
                ));
            }
            if fields[0].is_empty() {
                return Err(Error::parse(path, line_no, "empty sequence name"));
            }
            let id = |s: &str, name: &str| -> Result<u64> {
                s.parse().map_err(|_| {
                    Error::parse(
                        path,
                        line_no,
                        format!("{name} `{s}` is not a frame id (a non-negative integer)"),
                    )
                })
            };
            let (t0, t1) = (id(fields[1], "t0")?, id(fields[2], "t1")?);
            if t0 == t1 {
                return Err(Error::parse(
                    path,
                    line_no,
                    format!("t0 = t1 = {t0}: a pair needs two different frames"),
                ));
            }
            list.pairs.push(Pair {
                sequence: fields[0].to_string(),
                t0,
                t1,
            });
            list.lines.push(line_no);
        }
        if !header_seen {
            return Err(Error::parse(
                path,
                text.lines().count().max(1),
                format!("no header `{HEADER}`"),
            ));
        }
        Ok(list)
    }

    /// Reads a pair list file.
    pub fn read(path: &Path) -> Result<PairList> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(Error::Missing {
                    path: path.to_path_buf(),
                    what: "pair list",
                });
            }
            Err(e) => return Err(Error::io(path, e)),
        };
        PairList::parse(&text, path)
    }

    /// The CSV text.
    pub fn to_csv(&self) -> String {
        let mut s = String::new();
        for c in &self.comments {
            s.push_str("# ");
            s.push_str(c);
            s.push('\n');
        }
        s.push_str(HEADER);
        s.push('\n');
        for p in &self.pairs {
            s.push_str(&format!("{},{},{}\n", p.sequence, p.t0, p.t1));
        }
        s
    }

    /// Writes the list atomically.
    pub fn write(&self, path: &Path) -> Result<()> {
        apr_cloud::io::write_atomic(path, self.to_csv().as_bytes())?;
        Ok(())
    }

    /// Every `step`-th pair (from the first), at most `max` of them, with a comment recording
    /// it: the reference's reduction of the nuScenes training list, `files[::3][:1200]`
    /// (FCGF_APR `lib/complement_data_loader.py`). `step` 0 is treated as 1.
    pub fn every_nth(&self, step: usize, max: usize) -> PairList {
        let step = step.max(1);
        let idx: Vec<usize> = (0..self.pairs.len()).step_by(step).take(max).collect();
        let mut comments = self.comments.clone();
        comments.push(format!("subset: every {step}-th pair, at most {max}"));
        PairList {
            comments,
            pairs: idx.iter().map(|&i| self.pairs[i].clone()).collect(),
            lines: idx
                .iter()
                .filter_map(|&i| self.lines.get(i).copied())
                .collect(),
        }
    }

    /// The line a pair came from, for messages (`?` for built lists).
    pub fn line_of(&self, index: usize) -> String {
        self.lines
            .get(index)
            .map_or_else(|| "?".to_string(), |l| l.to_string())
    }
}

/// What [`check_pairs`] found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PairCheck {
    /// Pairs in the list.
    pub num_pairs: usize,
    /// Pairs whose two frames exist.
    pub num_complete: usize,
    /// Sequences whose folder is absent: (name, expected folder, pairs naming it).
    pub missing_sequences: Vec<(String, PathBuf, usize)>,
    /// Sequences that failed to open for another reason: (name, error message, pairs).
    pub broken_sequences: Vec<(String, String, usize)>,
    /// Frames absent from present sequences: (line, sequence, frame id), in list order.
    pub missing_frames: Vec<(String, String, u64)>,
}

impl PairCheck {
    /// Whether every pair's frames exist.
    pub fn is_complete(&self) -> bool {
        self.num_complete == self.num_pairs
    }

    /// A multi-part summary: per missing sequence, per broken sequence, then the first missing
    /// frames with their lines.
    pub fn summary(&self) -> String {
        let mut parts = vec![format!(
            "{} of {} pairs have both frames",
            self.num_complete, self.num_pairs
        )];
        for (name, dir, n) in &self.missing_sequences {
            parts.push(format!(
                "sequence {name}: folder {} absent ({n} pairs)",
                dir.display()
            ));
        }
        for (name, err, n) in &self.broken_sequences {
            parts.push(format!(
                "sequence {name}: cannot be opened ({n} pairs): {err}"
            ));
        }
        if !self.missing_frames.is_empty() {
            let shown: Vec<String> = self
                .missing_frames
                .iter()
                .take(5)
                .map(|(line, seq, id)| format!("line {line}: sequence {seq} frame {id}"))
                .collect();
            let more = self.missing_frames.len().saturating_sub(5);
            parts.push(format!(
                "{} missing frames ({}{})",
                self.missing_frames.len(),
                shown.join(", "),
                if more > 0 {
                    format!(", and {more} more")
                } else {
                    String::new()
                }
            ));
        }
        parts.join("; ")
    }

    /// `Ok` when complete, else [`Error::MissingFrames`] naming `path`.
    pub fn into_result(self, path: &Path) -> Result<PairCheck> {
        if self.is_complete() {
            Ok(self)
        } else {
            Err(Error::MissingFrames {
                path: path.to_path_buf(),
                summary: self.summary(),
            })
        }
    }
}

/// Checks every pair of `list` against `dataset` (module docs). Never fails on missing data;
/// use [`PairCheck::into_result`] to turn gaps into an error.
pub fn check_pairs(list: &PairList, dataset: &Dataset) -> PairCheck {
    let mut by_seq: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, p) in list.pairs.iter().enumerate() {
        by_seq
            .entry(dataset.canonical_name(&p.sequence))
            .or_default()
            .push(i);
    }
    let mut check = PairCheck {
        num_pairs: list.pairs.len(),
        ..Default::default()
    };
    let mut missing: Vec<(usize, String, String, u64)> = Vec::new();
    for (name, idx) in &by_seq {
        let dir = dataset.sequence_dir(name);
        if !dir.is_dir() {
            check.missing_sequences.push((name.clone(), dir, idx.len()));
            continue;
        }
        // Only the frame listing is needed; poses are not read here.
        let frames = match crate::sequence::list_frames(&dir.join("velodyne"), ".bin") {
            Ok(f) => f,
            Err(e) => {
                check
                    .broken_sequences
                    .push((name.clone(), e.to_string(), idx.len()));
                continue;
            }
        };
        let ids: std::collections::HashSet<u64> = frames.iter().map(|f| f.id).collect();
        for &i in idx {
            let p = &list.pairs[i];
            let mut ok = true;
            for t in [p.t0, p.t1] {
                if !ids.contains(&t) {
                    ok = false;
                    missing.push((i, list.line_of(i), name.clone(), t));
                }
            }
            if ok {
                check.num_complete += 1;
            }
        }
    }
    missing.sort_by_key(|m| m.0);
    check.missing_frames = missing.into_iter().map(|(_, l, s, t)| (l, s, t)).collect();
    check
}

/// Reads a pair list and requires every frame to exist under `dataset`.
pub fn load_pairs(path: &Path, dataset: &Dataset) -> Result<PairList> {
    let list = PairList::read(path)?;
    check_pairs(&list, dataset).into_result(path)?;
    Ok(list)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_round_trip_with_comments() {
        let list = PairList::new(
            vec!["apr pair list".into(), "rule: test".into()],
            vec![
                Pair {
                    sequence: "8".into(),
                    t0: 1,
                    t1: 30,
                },
                Pair {
                    sequence: "n008-2018-08-01-15-34-25-0400".into(),
                    t0: 158,
                    t1: 171,
                },
            ],
        );
        let text = list.to_csv();
        assert!(text.starts_with("# apr pair list\n# rule: test\nsequence,t0,t1\n8,1,30\n"));
        let back = PairList::parse(&text, Path::new("x.csv")).unwrap();
        assert_eq!(back.pairs, list.pairs);
        assert_eq!(back.comments, list.comments);
        assert_eq!(back.lines, vec![4, 5]);
    }

    #[test]
    fn every_nth_is_the_reference_slice() {
        let pairs: Vec<Pair> = (0..10)
            .map(|i| Pair {
                sequence: "s".into(),
                t0: i,
                t1: i + 1,
            })
            .collect();
        let list = PairList::new(vec![], pairs);
        let sub = list.every_nth(3, 1200);
        let t0: Vec<u64> = sub.pairs.iter().map(|p| p.t0).collect();
        assert_eq!(t0, [0, 3, 6, 9]); // files[::3]
        assert_eq!(list.every_nth(3, 2).pairs.len(), 2); // [:2]
        assert!(sub.comments[0].contains("every 3-th"));
    }

    #[test]
    fn malformed_lists_name_file_and_line() {
        let p = Path::new("lists/bad.csv");
        let cases = [
            ("seq,a,b\n8,1,2\n", "bad.csv:1:", "header"),
            ("sequence,t0,t1\n8,1\n", "bad.csv:2:", "3 fields"),
            ("# c\nsequence,t0,t1\n8,1,2\n8,x,2\n", "bad.csv:4:", "`x`"),
            ("sequence,t0,t1\n8,-1,2\n", "bad.csv:2:", "`-1`"),
            ("# only a comment\n", "bad.csv:1:", "no header"),
            ("sequence,t0,t1\n,1,2\n", "bad.csv:2:", "empty sequence"),
            (
                "sequence,t0,t1\n8,1,2\n8,7,7\n",
                "bad.csv:3:",
                "t0 = t1 = 7",
            ),
        ];
        for (text, at, what) in cases {
            let e = PairList::parse(text, p).unwrap_err().to_string();
            assert!(e.contains(at) && e.contains(what), "{text:?}: {e}");
        }
    }
}
