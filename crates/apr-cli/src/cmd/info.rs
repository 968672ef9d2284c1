//! `apr info FILE…`: what is in a point-cloud file.
//!
//! Reads each file with the default policy (non-finite points dropped and counted, see
//! `apr_cloud::io::NonFinitePolicy`) and prints its format, point count, bounds, intensity
//! range, the attributes present and the number of NaN/infinite points; `--json` prints the
//! same as one JSON object per file (one per line), for scripts.

use std::path::PathBuf;

use apr_cloud::io::{self, ReadOptions, ReadOutcome};

/// Arguments of `apr info`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Point-cloud files; the format follows the extension (.bin, .pcd.bin, .ply, .pcd, .npy).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// One JSON object per file (one per line) instead of the text blocks: `file`, `format`,
    /// `points`, `bounds` (`min`, `max` in metres, null without points), `intensity` (`[lo, hi]` or
    /// null), `attributes`, `non_finite`.
    #[arg(long)]
    json: bool,
}

/// Prints one block per file; stops at the first file that cannot be read.
pub fn run(args: Args) -> anyhow::Result<()> {
    for path in &args.files {
        // The error names the file already; no extra context needed for a one-line message.
        let outcome = io::read_with(path, &ReadOptions::default())?;
        if args.json {
            println!("{}", describe_json(&path.display().to_string(), &outcome));
        } else {
            print!("{}", describe(&path.display().to_string(), &outcome));
        }
    }
    Ok(())
}

/// The finite intensity range, if any.
fn intensity_range(o: &ReadOutcome) -> Option<Option<(f32, f32)>> {
    o.cloud.intensity().map(|v| {
        let (lo, hi) = v
            .iter()
            .copied()
            .filter(|x| x.is_finite())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), x| {
                (lo.min(x), hi.max(x))
            });
        (lo <= hi).then_some((lo, hi))
    })
}

/// The JSON object `apr info --json` prints for one file.
fn describe_json(name: &str, o: &ReadOutcome) -> serde_json::Value {
    let c = &o.cloud;
    serde_json::json!({
        "file": name,
        "format": o.format.to_string(),
        "points": c.len(),
        "bounds": c.bounds().map(|b| serde_json::json!({ "min": b.min, "max": b.max })),
        "intensity": intensity_range(o).flatten().map(|(lo, hi)| [lo, hi]),
        "attributes": io::attribute_names(c),
        "non_finite": o.num_non_finite,
    })
}

/// The text block `apr info` prints for one file.
fn describe(name: &str, o: &ReadOutcome) -> String {
    let c = &o.cloud;
    let mut s = format!("{name}\n  format:     {}\n", o.format);
    s += &format!("  points:     {}\n", c.len());
    match c.bounds() {
        Some(b) => {
            s += &format!(
                "  bounds:     x [{:.3}, {:.3}]  y [{:.3}, {:.3}]  z [{:.3}, {:.3}] m\n",
                b.min[0], b.max[0], b.min[1], b.max[1], b.min[2], b.max[2]
            );
        }
        None => s += "  bounds:     (no points)\n",
    }
    match intensity_range(o) {
        Some(Some((lo, hi))) => s += &format!("  intensity:  [{lo}, {hi}]\n"),
        Some(None) => s += "  intensity:  (no finite values)\n",
        None => {}
    }
    let attrs = io::attribute_names(c);
    s += &format!(
        "  attributes: {}\n",
        if attrs.is_empty() {
            "none".to_string()
        } else {
            attrs.join(", ")
        }
    );
    s += &format!("  non-finite: {} (dropped)\n", o.num_non_finite);
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use apr_cloud::PointCloud;
    use apr_cloud::io::Format;

    #[test]
    fn block_lists_everything() {
        let cloud =
            PointCloud::with_intensity(vec![[0.0, -1.0, 2.0], [3.0, 4.0, -5.0]], vec![0.25, 0.75])
                .unwrap();
        let o = ReadOutcome {
            cloud,
            format: Format::KittiBin,
            num_non_finite: 3,
        };
        let s = describe("f.bin", &o);
        assert!(s.starts_with("f.bin\n"));
        assert!(s.contains("format:     KITTI .bin"), "{s}");
        assert!(s.contains("points:     2"), "{s}");
        assert!(
            s.contains("x [0.000, 3.000]  y [-1.000, 4.000]  z [-5.000, 2.000]"),
            "{s}"
        );
        assert!(s.contains("intensity:  [0.25, 0.75]"), "{s}");
        assert!(s.contains("attributes: intensity"), "{s}");
        assert!(s.contains("non-finite: 3"), "{s}");
        let j = describe_json("f.bin", &o);
        assert_eq!(j["points"], 2);
        assert_eq!(j["format"], "KITTI .bin");
        assert_eq!(j["bounds"]["min"], serde_json::json!([0.0, -1.0, -5.0]));
        assert_eq!(j["intensity"], serde_json::json!([0.25, 0.75]));
        assert_eq!(j["attributes"], serde_json::json!(["intensity"]));
        assert_eq!(j["non_finite"], 3);
    }
}
