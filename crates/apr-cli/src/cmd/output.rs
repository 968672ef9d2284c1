//! The outputs of an evaluation, shared by `apr eval`, `apr demo` and `apr register`: the
//! dataset as a pair source, the progress bar (one line per pair without a terminal), the
//! record log that makes an evaluation resumable (`records.jsonl`), and the files of an output
//! folder (`results.csv`, `report.md`, `report.json`, `rr_vs_distance.png`, `bev/`), plus the
//! tables printed to stdout.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use apr_cloud::{PointCloud, Pose};
use apr_data::{Dataset, Pair, Sequence};
use apr_model::eval::{EvalObserver, EvalReport, PairRecord, PairSource, PairStatus, records_csv};
use indicatif::{ProgressBar, ProgressStyle};

use crate::plot::{LineChart, Series};

/// Ground truths and frames of a dataset, sequences opened on first use.
pub struct DatasetSource<'a> {
    dataset: &'a Dataset,
    sequences: HashMap<String, Result<Arc<Sequence>, String>>,
}

impl<'a> DatasetSource<'a> {
    /// A source over `dataset`.
    pub fn new(dataset: &'a Dataset) -> Self {
        DatasetSource {
            dataset,
            sequences: HashMap::new(),
        }
    }

    fn sequence(&mut self, name: &str) -> Result<Arc<Sequence>, String> {
        let ds = self.dataset;
        self.sequences
            .entry(ds.canonical_name(name))
            .or_insert_with(|| ds.open(name).map(Arc::new).map_err(|e| e.to_string()))
            .clone()
    }
}

impl PairSource for DatasetSource<'_> {
    fn ground_truth(&mut self, pair: &Pair) -> Result<Pose, String> {
        let seq = self.sequence(&pair.sequence)?;
        let p0 = seq.require_position(pair.t0).map_err(|e| e.to_string())?;
        let p1 = seq.require_position(pair.t1).map_err(|e| e.to_string())?;
        Ok(seq.relative_pose(p0, p1))
    }

    fn frame(&mut self, sequence: &str, frame: u64) -> Result<Arc<PointCloud>, String> {
        let seq = self.sequence(sequence)?;
        let p = seq.require_position(frame).map_err(|e| e.to_string())?;
        seq.frame(p).map_err(|e| e.to_string())
    }
}

/// A progress bar over pairs × methods; without a terminal, one line per pair.
pub struct Progress {
    bar: ProgressBar,
    methods: usize,
    line: Vec<String>,
}

impl Progress {
    /// A bar titled `prefix`.
    pub fn new(prefix: &str) -> Self {
        let bar = ProgressBar::new(0).with_style(
            ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} registrations {elapsed_precise} ETA {eta} {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        bar.set_prefix(prefix.to_string());
        Progress {
            bar,
            methods: 1,
            line: Vec::new(),
        }
    }

    /// Removes the bar.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

fn verdict(r: &PairRecord) -> String {
    match r.status {
        PairStatus::Registered => format!(
            "{} (RRE {:.2}°, RTE {:.2} m)",
            if r.normal {
                "ok"
            } else if r.loose {
                "loose only"
            } else {
                "FAIL"
            },
            r.rre_deg.unwrap_or(f64::NAN),
            r.rte_m.unwrap_or(f64::NAN)
        ),
        s => s.name().to_string(),
    }
}

impl EvalObserver for Progress {
    fn on_start(&mut self, num_pairs: usize, methods: &[String]) {
        self.methods = methods.len().max(1);
        self.bar.set_length((num_pairs * methods.len()) as u64);
        self.bar.reset_eta();
    }

    fn should_stop(&mut self) -> bool {
        crate::stop::requested()
    }

    fn on_record(&mut self, r: &PairRecord) {
        self.bar.inc(1);
        self.bar.set_message(format!(
            "{} {} {}->{}: {}",
            r.method,
            r.sequence,
            r.t0,
            r.t1,
            verdict(r)
        ));
        if self.bar.is_hidden() {
            self.line.push(format!("{} {}", r.method, verdict(r)));
            if self.line.len() == self.methods {
                eprintln!(
                    "[{}/{}] pair {} {}->{} ({}): {}",
                    self.bar.position() / self.methods as u64,
                    self.bar.length().unwrap_or(0) / self.methods as u64,
                    r.sequence,
                    r.t0,
                    r.t1,
                    r.distance_m
                        .map_or("no ground truth".to_string(), |d| format!("{d:.1} m")),
                    self.line.join("; ")
                );
                self.line.clear();
            }
        }
    }
}

/// What [`write_outputs`] wrote.
#[derive(Debug, Clone)]
pub struct Written {
    /// Per-pair CSV.
    pub results_csv: PathBuf,
    /// Markdown report.
    pub report_md: PathBuf,
    /// JSON report.
    pub report_json: PathBuf,
    /// RR-against-distance chart.
    pub chart_png: PathBuf,
    /// Bird's-eye views.
    pub bev: Vec<PathBuf>,
}

pub(crate) fn write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    apr_cloud::io::write_atomic(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// File-name form of a method name.
pub(crate) fn slug(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect();
    s.split('-')
        .filter(|p| !p.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}

/// The RR-per-bin chart of a report.
pub fn rr_chart(report: &EvalReport) -> LineChart {
    let c = report.config.bin_criterion;
    let crit = c.criterion();
    let max_d = report
        .config
        .bins
        .iter()
        .map(|b| b[1])
        .fold(0.0f64, f64::max)
        .max(1.0);
    LineChart {
        title: format!(
            "Registration recall by distance ({} criterion, {} deg / {} m)",
            c.name(),
            crit.max_rre_deg,
            crit.max_rte_m
        ),
        x_label: "distance between the two LiDAR centres (m)".to_string(),
        y_label: "RR (%)".to_string(),
        x_range: (0.0, max_d),
        y_range: (-4.0, 104.0),
        // Each bin with its number of pairs (the same for every method: failures count).
        x_ticks: report
            .config
            .bins
            .iter()
            .enumerate()
            .map(|(i, b)| {
                let n = report
                    .methods
                    .iter()
                    .filter_map(|m| m.bins.get(i).map(|bs| bs.num_pairs))
                    .max()
                    .unwrap_or(0);
                (
                    0.5 * (b[0] + b[1]),
                    format!("[{}, {}]\nn = {n}", b[0], b[1]),
                )
            })
            .collect(),
        y_ticks: vec![0.0, 20.0, 40.0, 60.0, 80.0, 100.0],
        y_decimals: 0,
        legend_outside: false,
        series: report
            .methods
            .iter()
            .enumerate()
            .map(|(i, m)| Series {
                name: m.method.clone(),
                color: apr_sim::bev::PALETTE[i % apr_sim::bev::PALETTE.len()],
                points: m
                    .bins
                    .iter()
                    .map(|b| (0.5 * (b.min_m + b.max_m), b.recall.map(|r| 100.0 * r)))
                    .collect(),
                // 95 % Wilson intervals: what a bin of a few pairs can and cannot tell.
                intervals: m
                    .bins
                    .iter()
                    .map(|b| {
                        apr_model::eval::stats::wilson_interval(
                            b.num_successful,
                            b.num_pairs,
                            apr_model::eval::stats::Z95,
                        )
                        .map(|[lo, hi]| (100.0 * lo, 100.0 * hi))
                    })
                    .collect(),
            })
            .collect(),
    }
}

/// The best and the worst registered pair of `method`: error measured as
/// `max(RRE / 1.5°, RTE / 0.6 m)` (1 = the normal criterion's edge).
pub fn best_and_worst<'r>(
    report: &'r EvalReport,
    method: &str,
) -> Option<(&'r PairRecord, &'r PairRecord)> {
    let score = |r: &PairRecord| {
        let e = r.pose_error();
        (e.rre_deg / 1.5).max(e.rte_m / 0.6)
    };
    let reg: Vec<&PairRecord> = report
        .records
        .iter()
        .filter(|r| r.method == method && r.status == PairStatus::Registered)
        .collect();
    let best = reg
        .iter()
        .copied()
        .min_by(|a, b| score(a).total_cmp(&score(b)))?;
    let worst = reg
        .iter()
        .copied()
        .max_by(|a, b| score(a).total_cmp(&score(b)))?;
    Some((best, worst))
}

/// A bird's-eye view of a registered pair: the target in blue, the source under the estimate
/// in orange, with caption lines (in the larger font where they fit).
fn bev_png(
    source: &mut dyn PairSource,
    r: &PairRecord,
    caption: &[String],
) -> anyhow::Result<Vec<u8>> {
    let est = r.estimate_pose().context("the pair has no estimate")?;
    // Far returns are sparse and stretch the image: keep 50 m around each sensor.
    let src = source
        .frame(&r.sequence, r.t0)
        .map_err(anyhow::Error::msg)?
        .crop_sphere([0.0; 3], 50.0);
    let tgt = source
        .frame(&r.sequence, r.t1)
        .map_err(anyhow::Error::msg)?
        .crop_sphere([0.0; 3], 50.0);
    let opts = apr_sim::bev::BevOptions {
        resolution: 0.15,
        max_pixels: 1400,
        max_height: Some(4.0),
        ..Default::default()
    };
    let img = apr_sim::bev::render(&[(&tgt, Pose::identity()), (&src, est)], &opts)?;
    let mut lines = caption.to_vec();
    lines.push(
        "target blue, source under the estimate orange; + the two sensors (points above 4 m \
         left out)"
            .to_string(),
    );
    let cv = crate::plot::annotate_bev(&img, &lines);
    cv.encode_png()
}

/// Writes `results.csv`, `report.md`, `report.json`, the chart and the bird's-eye views into
/// `dir`.
pub fn write_outputs(
    report: &EvalReport,
    dir: &Path,
    source: &mut dyn PairSource,
    title: &str,
    preamble: &[String],
) -> anyhow::Result<Written> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let [results_csv, report_md, report_json, chart_png] = OUTPUT_FILES.map(|f| dir.join(f));
    let w = Written {
        results_csv,
        report_md,
        report_json,
        chart_png,
        bev: Vec::new(),
    };
    write(&w.results_csv, records_csv(&report.records).as_bytes())?;
    let mut md = report.to_markdown(title, preamble);
    md.push_str(
        "\nFiles: `results.csv` (one row per pair and method), `report.json` (everything), \
         `rr_vs_distance.png`, `bev/` (best and worst pair of each method).\n",
    );
    write(&w.report_md, md.as_bytes())?;
    write(&w.report_json, report.to_json()?.as_bytes())?;
    write(
        &w.chart_png,
        &rr_chart(report).render(1000, 600).encode_png()?,
    )?;
    let bev_dir = dir.join(BEV_DIR);
    std::fs::create_dir_all(&bev_dir).with_context(|| format!("creating {}", bev_dir.display()))?;
    let mut w = w;
    for m in &report.methods {
        let Some((best, worst)) = best_and_worst(report, &m.method) else {
            continue;
        };
        for (kind, r) in [("best", best), ("worst", worst)] {
            let caption = [
                format!(
                    "{} {kind}: sequence {} frames {} -> {}, {:.1} m apart",
                    m.method,
                    r.sequence,
                    r.t0,
                    r.t1,
                    r.distance_m.unwrap_or(f64::NAN)
                ),
                format!(
                    "RRE {:.2} deg, RTE {:.2} m: {}",
                    r.rre_deg.unwrap_or(f64::NAN),
                    r.rte_m.unwrap_or(f64::NAN),
                    if r.strict {
                        "strict ok"
                    } else if r.normal {
                        "normal ok"
                    } else if r.loose {
                        "loose ok"
                    } else {
                        "failed"
                    }
                ),
            ];
            let path = bev_dir.join(format!("{}-{kind}.png", slug(&m.method)));
            match bev_png(source, r, &caption) {
                Ok(png) => {
                    write(&path, &png)?;
                    w.bev.push(path);
                }
                Err(e) => tracing::warn!("bird's-eye view of {}: {e:#}", path.display()),
            }
        }
    }
    Ok(w)
}

/// Prints the two tables to stdout.
pub fn print_tables(report: &EvalReport) {
    println!(
        "\nTable 3: RR (%) per distance bin, {} criterion (successes/pairs)\n",
        report.config.bin_criterion.label()
    );
    print!("{}", report.table3_markdown());
    println!("\nTable 1: mean RRE (°) / RTE (cm) over accepted pairs, RR (%) over all pairs\n");
    print!("{}", report.table1_markdown());
    let failed: usize = report
        .methods
        .iter()
        .map(|m| m.num_pairs - m.num_registered)
        .sum();
    if failed > 0 {
        println!("\n{failed} registrations without an estimate count as failures (see report.md).");
    }
}

/// The files [`write_outputs`] writes: results, report, JSON, chart (in this order).
const OUTPUT_FILES: [&str; 4] = [
    "results.csv",
    "report.md",
    "report.json",
    "rr_vs_distance.png",
];

/// The folder of the bird's-eye views [`write_outputs`] draws.
const BEV_DIR: &str = "bev";

/// The file of `apr eval`'s incremental records, in its output folder.
pub const RECORDS_LOG: &str = "records.jsonl";

/// One line of [`RECORDS_LOG`] after the settings line.
#[derive(serde::Serialize, serde::Deserialize)]
pub(crate) struct LoggedPair {
    pair_index: usize,
    records: Vec<PairRecord>,
}

/// Reads the records of an earlier evaluation with the same `settings` (its first line); a
/// torn last line (a kill while writing) is dropped.
/// Which settings differ, named for a person: the specific keys first (`seed` differs);
/// when only the catch-all `options` (every parsed option, as text) differs, the first option
/// that does (`--foo: now 1, was 0`).
fn settings_difference(saved: &serde_json::Value, now: &serde_json::Value) -> String {
    let Some(o) = now.as_object() else {
        return "the settings line is not an object".into();
    };
    let differing: Vec<&str> = o
        .keys()
        .filter(|k| saved.get(k.as_str()) != o.get(k.as_str()))
        .map(String::as_str)
        .collect();
    let specific: Vec<String> = differing
        .iter()
        .filter(|k| **k != "options")
        .map(|k| format!("`{k}` differs"))
        .collect();
    if !specific.is_empty() {
        return specific.join(", ");
    }
    let text = |v: Option<&serde_json::Value>| v.and_then(|v| v.as_str()).unwrap_or("").to_string();
    let (was, is) = (text(saved.get("options")), text(o.get("options")));
    let (was, is) = (debug_fields(&was), debug_fields(&is));
    match is.iter().zip(&was).find(|(a, b)| a != b) {
        Some((a, b)) => format!("option `{a}`, was `{b}`"),
        None if differing.is_empty() => "a key is missing".into(),
        None => "`options` differs".into(),
    }
}

/// The fields of a struct's `Debug` text, `Name { a: 1, b: [2, 3], c: "x, y" }` →
/// `["a: 1", "b: [2, 3]", "c: \"x, y\""]`: split at the commas outside brackets and strings.
fn debug_fields(text: &str) -> Vec<String> {
    let body = text
        .find('{')
        .and_then(|i| text.rfind('}').map(|j| &text[i + 1..j]))
        .unwrap_or(text);
    let (mut fields, mut field) = (Vec::new(), String::new());
    let (mut depth, mut in_string, mut escaped) = (0i32, false, false);
    for ch in body.chars() {
        if in_string {
            in_string = escaped || ch != '"';
            escaped = !escaped && ch == '\\';
        } else {
            match ch {
                '"' => in_string = true,
                '(' | '[' | '{' => depth += 1,
                ')' | ']' | '}' => depth -= 1,
                ',' if depth == 0 => {
                    fields.push(std::mem::take(&mut field).trim().to_string());
                    continue;
                }
                _ => {}
            }
        }
        field.push(ch);
    }
    if !field.trim().is_empty() {
        fields.push(field.trim().to_string());
    }
    fields
}

pub(crate) fn read_log(
    path: &Path,
    settings: &serde_json::Value,
) -> anyhow::Result<BTreeMap<usize, Vec<PairRecord>>> {
    let text = std::fs::read_to_string(path).with_context(|| {
        format!(
            "--resume: reading {} (is --out the folder of the evaluation to continue?)",
            path.display()
        )
    })?;
    let mut lines = text.lines();
    let first: serde_json::Value = lines
        .next()
        .and_then(|l| serde_json::from_str(l).ok())
        .with_context(|| format!("{}: no settings line", path.display()))?;
    let saved = first.get("settings").unwrap_or(&serde_json::Value::Null);
    if saved != settings {
        bail!(
            "--resume: {} was written by an evaluation with other settings ({}); give the same \
             options, or drop --resume to start over",
            path.display(),
            settings_difference(saved, settings)
        );
    }
    let all: Vec<&str> = lines.collect();
    let mut done = BTreeMap::new();
    for (k, line) in all.iter().enumerate() {
        match serde_json::from_str::<LoggedPair>(line) {
            Ok(p) => {
                done.insert(p.pair_index, p.records);
            }
            Err(_) if k + 1 == all.len() => {
                eprintln!("{}: dropping a torn last line", path.display());
            }
            Err(e) => bail!("{}:{}: {e}", path.display(), k + 2),
        }
    }
    Ok(done)
}

/// Removes what an earlier evaluation wrote into `dir`, so that a new one leaves nothing
/// stale beside its own outputs.
pub fn remove_outputs(dir: &Path) -> anyhow::Result<()> {
    for name in OUTPUT_FILES.iter().chain(&[RECORDS_LOG, "pairs.csv"]) {
        let p = dir.join(name);
        if p.exists() {
            std::fs::remove_file(&p)
                .with_context(|| format!("removing the old {}", p.display()))?;
        }
    }
    let bev = dir.join(BEV_DIR);
    if bev.is_dir() {
        std::fs::remove_dir_all(&bev)
            .with_context(|| format!("removing the old {}", bev.display()))?;
    }
    Ok(())
}

/// The append-only record log of a running evaluation.
pub(crate) struct RecordLog {
    file: std::fs::File,
    path: PathBuf,
    pub(crate) error: Option<anyhow::Error>,
}

impl RecordLog {
    /// Rewrites `path` with the settings line and the `done` records (a clean file to append
    /// to), then opens it for appending.
    pub(crate) fn open(
        path: &Path,
        settings: &serde_json::Value,
        done: &BTreeMap<usize, Vec<PairRecord>>,
    ) -> anyhow::Result<RecordLog> {
        let mut text = serde_json::to_string(&serde_json::json!({ "settings": settings }))?;
        text.push('\n');
        for (i, records) in done {
            text.push_str(&serde_json::to_string(&LoggedPair {
                pair_index: *i,
                records: records.clone(),
            })?);
            text.push('\n');
        }
        apr_cloud::io::write_atomic(path, text.as_bytes())?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(RecordLog {
            file,
            path: path.to_path_buf(),
            error: None,
        })
    }

    fn append(&mut self, index: usize, records: &[PairRecord]) {
        if self.error.is_some() {
            return;
        }
        let result = (|| -> anyhow::Result<()> {
            use std::io::Write;
            let mut line = serde_json::to_string(&LoggedPair {
                pair_index: index,
                records: records.to_vec(),
            })?;
            line.push('\n');
            self.file.write_all(line.as_bytes())?;
            self.file.sync_data()?;
            Ok(())
        })();
        if let Err(e) = result {
            self.error = Some(e.context(format!("writing {}", self.path.display())));
        }
    }
}

/// [`Progress`] plus the record log; stops at an interrupt or a log write error.
pub(crate) struct Logged<'a> {
    pub(crate) progress: &'a mut Progress,
    pub(crate) log: &'a mut RecordLog,
    /// Pairs done by an earlier run (counted on the bar from the start).
    pub(crate) reused: usize,
}

impl EvalObserver for Logged<'_> {
    fn on_start(&mut self, num_pairs: usize, methods: &[String]) {
        self.progress.on_start(num_pairs, methods);
        self.progress.bar.inc((self.reused * methods.len()) as u64);
    }
    fn on_record(&mut self, record: &PairRecord) {
        self.progress.on_record(record);
    }
    fn on_pair_done(&mut self, index: usize, records: &[PairRecord]) {
        self.log.append(index, records);
    }
    fn should_stop(&mut self) -> bool {
        self.log.error.is_some() || crate::stop::requested()
    }
}

#[cfg(test)]
mod tests {
    use super::settings_difference;
    use serde_json::json;

    #[test]
    fn a_refused_resume_names_the_setting_that_differs() {
        let saved =
            json!({"seed": 0, "icp": false, "options": "Args { seed: 0, icp: false, turn: None }"});
        // A specific key is named, not the catch-all that also differs.
        let now =
            json!({"seed": 1, "icp": false, "options": "Args { seed: 1, icp: false, turn: None }"});
        assert_eq!(settings_difference(&saved, &now), "`seed` differs");
        // Only the catch-all differs (an option without its own key): the option is named.
        let now = json!({"seed": 0, "icp": false, "options": "Args { seed: 0, icp: false, turn: Some(3) }"});
        assert_eq!(
            settings_difference(&saved, &now),
            "option `turn: Some(3)`, was `turn: None`"
        );
        // Lists and strings with commas inside stay one option each.
        let saved =
            json!({"options": r#"Args { estimator: [Ransac, Graph], out: "a, b", seed: 0 }"#});
        let now =
            json!({"options": r#"Args { estimator: [Ransac, Graph], out: "a, b", seed: 2 }"#});
        assert_eq!(
            settings_difference(&saved, &now),
            "option `seed: 2`, was `seed: 0`"
        );
        let now = json!({"options": r#"Args { estimator: [Ransac], out: "a, b", seed: 0 }"#});
        assert_eq!(
            settings_difference(&saved, &now),
            "option `estimator: [Ransac]`, was `estimator: [Ransac, Graph]`"
        );
    }
}
