//! Robustness section of the report for runs with a campaign (tables `scenarios`, `clearance`
//! and `trials`, joined on experiment and trial): outcome counts with 95 % Wilson intervals, the
//! histogram of the exact min ρ − r_s, success rate against each varied scenario parameter
//! (figures), and the 10 worst trials with their parameters and the command that re-runs one
//! alone (`--set only=K`, the convention of `scripts/robustness/obstacles.rhai`).
//!
//! Invariant: computed from the Parquet tables alone; a run without `scenarios` has no section.

use super::canvas::{color, FigureSpec, Line, Markers, Panel, Stroke};
use super::tables::{f64s, strs, RunData};
use super::{ImageFormat, ReportError, FIGURES_DIR};
use crate::campaign::col as cc;
// Columns of the trial tables (`steps`, `trace`, `trials`).
use crate::mpc::tables::col as tc;
use crate::store::{EXPERIMENT, TRIAL};
use polars::prelude::*;
use std::collections::HashMap;
use std::fmt::Write;
use std::path::Path;

/// z of a two-sided 95 % interval.
const Z95: f64 = 1.959_963_984_540_054;

/// Wilson score interval of k successes in n trials at 95 % (E. B. Wilson 1927):
/// (p̂ + z²/2n ± z √(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n).
pub fn wilson_interval(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let z2 = Z95 * Z95;
    let centre = p + z2 / (2.0 * n);
    let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    let d = 1.0 + z2 / n;
    // At k = 0 (k = n) the bound is exactly 0 (1); the formula leaves a rounding residue.
    let lo = if k == 0.0 { 0.0 } else { (centre - half) / d };
    let hi = if k == n { 1.0 } else { (centre + half) / d };
    (lo.max(0.0), hi.min(1.0))
}

/// Scenario columns that are identifiers or text, not varied parameters.
const NOT_PARAMETERS: &[&str] = &[
    EXPERIMENT.name,
    TRIAL.name,
    cc::SEED.name,
    cc::PATH_SPEC.name,
];

/// One trial of the campaign with its outcome and clearance.
struct Row {
    experiment: String,
    trial: i64,
    outcome: String,
    margin_um: f64,
    collision: bool,
    index: usize,
}

fn success(r: &Row) -> bool {
    r.outcome == "completed" && !(r.margin_um < 0.0) && !r.collision
}

/// The markdown of the robustness section (figures written under `<run>/figures/`), or None when
/// the run has no campaign.
pub fn section(dir: &Path, run: &RunData, svg: bool) -> Result<Option<String>, ReportError> {
    let (Some(scen), Some(trials)) = (run.scenarios.as_ref(), run.trials.as_ref()) else {
        return Ok(None);
    };
    let clearance = run.clearance.as_ref();
    let key = |df: &DataFrame, i: usize| -> Option<(String, i64)> {
        let e = strs(df, EXPERIMENT.name)?.get(i)?.clone();
        let t = f64s(df, TRIAL.name)?.get(i).copied()? as i64;
        Some((e, t))
    };
    let mut outcome: HashMap<(String, i64), String> = HashMap::new();
    let outs = strs(trials, tc::OUTCOME.name).unwrap_or_default();
    for (i, o) in outs.iter().enumerate() {
        if let Some(k) = key(trials, i) {
            outcome.insert(k, o.clone());
        }
    }
    let mut margin: HashMap<(String, i64), (f64, bool)> = HashMap::new();
    if let Some(c) = clearance {
        let m = f64s(c, cc::MIN_MARGIN_UM.name).unwrap_or_default();
        let col = f64s(c, cc::COLLISION_EXACT.name).unwrap_or_default();
        for i in 0..c.height() {
            if let Some(k) = key(c, i) {
                let v = (*m.get(i).unwrap_or(&f64::NAN), col.get(i) == Some(&1.0));
                margin.insert(k, v);
            }
        }
    }
    let rows: Vec<Row> = (0..scen.height())
        .filter_map(|i| {
            let k = key(scen, i)?;
            let (m, c) = margin.get(&k).copied().unwrap_or((f64::NAN, false));
            Some(Row {
                outcome: outcome.get(&k).cloned().unwrap_or_else(|| "missing".into()),
                experiment: k.0,
                trial: k.1,
                margin_um: m,
                collision: c,
                index: i,
            })
        })
        .collect();
    let n = rows.len();
    let mut s = String::from("\n## Robustness campaign\n\n");
    let _ = writeln!(
        s,
        "{n} trials from table `scenarios` joined with `trials` and `clearance` on (experiment, \
         trial). ρ is exact between trace samples (segment-to-point distance along the true \
         trajectory). Intervals: 95 % Wilson score.\n"
    );
    s.push_str("| quantity | trials | share | 95 % interval |\n| --- | ---: | ---: | --- |\n");
    let mut kinds: Vec<String> = rows.iter().map(|r| r.outcome.clone()).collect();
    kinds.sort();
    kinds.dedup();
    let mut counts: Vec<(String, usize)> = vec![
        (
            "success (completed, ρ ≥ r_s, no collision)".into(),
            rows.iter().filter(|r| success(r)).count(),
        ),
        (
            "true ρ < r_s (exact)".into(),
            rows.iter().filter(|r| r.margin_um < 0.0).count(),
        ),
        (
            "collision (ρ < r_c, exact)".into(),
            rows.iter().filter(|r| r.collision).count(),
        ),
    ];
    for k in &kinds {
        counts.push((
            format!("outcome `{k}`"),
            rows.iter().filter(|r| &r.outcome == k).count(),
        ));
    }
    for (label, k) in &counts {
        let (lo, hi) = wilson_interval(*k, n);
        let _ = writeln!(
            s,
            "| {label} | {k} | {:.1} % | {:.1}–{:.1} % |",
            100.0 * *k as f64 / n.max(1) as f64,
            100.0 * lo,
            100.0 * hi
        );
    }
    // Histogram of min ρ − r_s.
    let margins: Vec<f64> = rows
        .iter()
        .map(|r| r.margin_um)
        .filter(|m| m.is_finite())
        .collect();
    let fig_dir = dir.join(FIGURES_DIR);
    let mut figures = Vec::new();
    if !margins.is_empty() {
        let width = 0.5;
        let lo = (margins.iter().cloned().fold(f64::INFINITY, f64::min) / width).floor() * width;
        let hi = margins.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let bins = (((hi - lo) / width).floor() as usize + 1).min(400);
        let mut h = vec![0usize; bins];
        for m in &margins {
            h[(((m - lo) / width) as usize).min(bins - 1)] += 1;
        }
        let mut pts = Vec::new();
        for (b, c) in h.iter().enumerate() {
            let x0 = lo + b as f64 * width;
            pts.extend([
                (x0, 0.0),
                (x0, *c as f64),
                (x0 + width, *c as f64),
                (x0 + width, 0.0),
            ]);
        }
        let max_c = *h.iter().max().unwrap_or(&1) as f64;
        let panel = Panel {
            title: "min ρ − r_s per trial (exact)".into(),
            x_label: "min ρ − r_s [µm]".into(),
            y_label: "trials".into(),
            lines: vec![
                Line {
                    label: Some(format!("{} trials", margins.len())),
                    points: pts,
                    color: color(0),
                    width: 2,
                    stroke: Stroke::Solid,
                },
                Line {
                    label: Some("ρ = r_s".into()),
                    points: vec![(0.0, 0.0), (0.0, max_c * 1.05)],
                    color: color(3),
                    width: 2,
                    stroke: Stroke::Dashed,
                },
            ],
            ..Default::default()
        };
        figures.push((
            "robustness_margin",
            FigureSpec {
                number: 0,
                title: "Robustness: clearance margin".into(),
                columns: 1,
                panel_size: (900, 520),
                panels: vec![panel],
            },
        ));
    }
    // Success rate against each varied numeric parameter (5 equal-count bins).
    let mut panels = Vec::new();
    for c in scen.columns() {
        let name = c.name().as_str();
        if NOT_PARAMETERS.contains(&name) {
            continue;
        }
        let Some(v) = f64s(scen, name) else { continue };
        let mut pairs: Vec<(f64, bool)> = rows
            .iter()
            .map(|r| (v[r.index], success(r)))
            .filter(|p| p.0.is_finite())
            .collect();
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let distinct = {
            let mut d: Vec<f64> = pairs.iter().map(|p| p.0).collect();
            d.dedup();
            d.len()
        };
        if distinct < 2 {
            continue;
        }
        let nb = distinct.min(5);
        let mut pts = Vec::new();
        let mut lo_pts = Vec::new();
        let mut hi_pts = Vec::new();
        for b in 0..nb {
            let part = &pairs[b * pairs.len() / nb..(b + 1) * pairs.len() / nb];
            if part.is_empty() {
                continue;
            }
            let x = part.iter().map(|p| p.0).sum::<f64>() / part.len() as f64;
            let k = part.iter().filter(|p| p.1).count();
            let (lo, hi) = wilson_interval(k, part.len());
            pts.push((x, 100.0 * k as f64 / part.len() as f64));
            lo_pts.push((x, 100.0 * lo));
            hi_pts.push((x, 100.0 * hi));
        }
        panels.push(Panel {
            title: name.to_string(),
            x_label: name.to_string(),
            y_label: "success [%]".into(),
            lines: vec![Line {
                label: None,
                points: pts.clone(),
                color: color(0),
                width: 2,
                stroke: Stroke::Solid,
            }],
            markers: vec![
                Markers {
                    label: Some("success".into()),
                    points: pts,
                    color: color(0),
                    size: 4,
                },
                Markers {
                    label: Some("95 % interval".into()),
                    points: lo_pts.into_iter().chain(hi_pts).collect(),
                    color: color(1),
                    size: 2,
                },
            ],
            y_range: Some((0.0, 105.0)),
            ..Default::default()
        });
    }
    if !panels.is_empty() {
        figures.push((
            "robustness_parameters",
            FigureSpec {
                number: 0,
                title: "Robustness: success rate against each varied parameter".into(),
                columns: 3,
                panel_size: (520, 360),
                panels,
            },
        ));
    }
    for (stem, spec) in &figures {
        spec.render(&fig_dir.join(format!("{stem}.png")), ImageFormat::Png)?;
        if svg {
            spec.render(&fig_dir.join(format!("{stem}.svg")), ImageFormat::Svg)?;
        }
        let _ = writeln!(s, "\n![{}]({FIGURES_DIR}/{stem}.png)", spec.title);
    }
    // The 10 worst trials: failures first, then the smallest margin.
    let mut worst: Vec<&Row> = rows.iter().collect();
    worst.sort_by(|a, b| {
        success(a)
            .cmp(&success(b))
            .then(a.margin_um.total_cmp(&b.margin_um))
    });
    worst.truncate(10);
    let params: Vec<&str> = scen
        .columns()
        .iter()
        .map(|c| c.name().as_str())
        .filter(|n| !NOT_PARAMETERS.contains(n))
        .collect();
    let _ = writeln!(
        s,
        "\n### The 10 worst trials\n\nFailures first, then the smallest min ρ − r_s. Every \
         scenario parameter: table `scenarios`.\n"
    );
    s.push_str("| experiment | trial | outcome | min ρ − r_s [µm] | parameters |\n");
    s.push_str("| --- | ---: | --- | ---: | --- |\n");
    for r in &worst {
        let mut p = Vec::new();
        for name in &params {
            let c = scen.column(name).expect("listed");
            let v = c.get(r.index).map(|v| v.to_string()).unwrap_or_default();
            let v = match v.parse::<f64>() {
                Ok(x) if v.contains('.') => format!("{x:.3}"),
                _ => v.trim_matches('"').to_string(),
            };
            p.push(format!("{name}={v}"));
        }
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.3} | {} |",
            r.experiment,
            r.trial,
            r.outcome,
            r.margin_um,
            p.join(", ")
        );
    }
    if let Some(r) = worst.first() {
        let m = &run.manifest;
        let mut cmd = format!("nanompc run {} --seed {}", m.script.path, m.seed);
        for (k, v) in &m.params {
            if k != "only" {
                let v = match v {
                    serde_json::Value::String(t) => t.clone(),
                    other => other.to_string(),
                };
                let _ = write!(cmd, " --set {k}={v}");
            }
        }
        let _ = writeln!(
            s,
            "\nRe-run one trial alone (here the worst, trial {}; same scenario, same result):\n\n\
             ```\n{cmd} --set only={}\n```",
            r.trial, r.trial
        );
    }
    Ok(Some(s))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_intervals_match_published_values() {
        // Wilson (1927) / Newcombe (1998) example: 81 of 263 → 0.2553–0.3662.
        let (lo, hi) = wilson_interval(81, 263);
        assert!(
            (lo - 0.2553).abs() < 5e-4 && (hi - 0.3662).abs() < 5e-4,
            "{lo} {hi}"
        );
        // 0 of 100: the lower bound is 0, the upper 3.70 %.
        let (lo, hi) = wilson_interval(0, 100);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.0370).abs() < 5e-4, "{hi}");
        let (lo, hi) = wilson_interval(100, 100);
        assert!((lo - 0.9630).abs() < 5e-4 && hi == 1.0);
    }
}
