//! Text output of the report: `report.md` (run header, per-experiment and per-trial tables,
//! fit quality, figure links, notes) and the aligned summary printed by `nanompc report`.

use super::{Report, RunData, FIGURES_DIR};
// Columns of the trial tables (`steps`, `trace`, `trials`).
use crate::mpc::tables::col as tc;
use std::fmt::Write;

fn f(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) => format!("{x:.digits$}"),
        None => "–".into(),
    }
}

fn u(v: Option<u64>) -> String {
    v.map_or("–".into(), |x| x.to_string())
}

fn compliance(viol: Option<u64>, incr: Option<u64>, applied: Option<u64>) -> String {
    match (viol, applied) {
        (Some(v), Some(n)) => format!("{v}+{} / {n}", u(incr)),
        (Some(v), None) => v.to_string(),
        _ => "–".into(),
    }
}

fn clearance(rho: Option<f64>, rs: Option<f64>, ok: Option<bool>) -> String {
    match (rho, rs, ok) {
        (Some(r), Some(s), Some(ok)) => {
            format!("{r:.2} (r_s {s}) {}", if ok { "ok" } else { "VIOLATED" })
        }
        (Some(r), _, _) => format!("{r:.2}"),
        _ => "–".into(),
    }
}

struct Table {
    head: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Table {
    fn new(head: &[&str]) -> Table {
        Table {
            head: head.iter().map(|s| s.to_string()).collect(),
            rows: Vec::new(),
        }
    }

    fn markdown(&self) -> String {
        let mut s = format!("| {} |\n", self.head.join(" | "));
        let _ = writeln!(s, "|{}", " --- |".repeat(self.head.len()));
        for r in &self.rows {
            let _ = writeln!(s, "| {} |", r.join(" | "));
        }
        s
    }

    fn aligned(&self) -> String {
        let n = self.head.len();
        let width: Vec<usize> = (0..n)
            .map(|i| {
                self.rows
                    .iter()
                    .map(|r| r[i].chars().count())
                    .chain([self.head[i].chars().count()])
                    .max()
                    .unwrap_or(0)
            })
            .collect();
        let line = |cells: &[String]| {
            let mut s = String::new();
            for (i, c) in cells.iter().enumerate() {
                let pad = width[i] - c.chars().count();
                if i == 0 {
                    s.push_str(c);
                    s.push_str(&" ".repeat(pad));
                } else {
                    s.push_str("  ");
                    s.push_str(&" ".repeat(pad));
                    s.push_str(c);
                }
            }
            s.trim_end().to_string() + "\n"
        };
        let mut s = line(&self.head);
        for r in &self.rows {
            s.push_str(&line(r));
        }
        s
    }
}

fn experiment_table(r: &Report) -> Table {
    let mut t = Table::new(&[
        "experiment",
        "trials",
        "completed",
        "mean err [µm]",
        "worst err [µm]",
        "mean ‖v‖ [µm/s]",
        "model ‖v‖ [µm/s]",
        "progress [µm/s]",
        "min ρ [µm]",
        "input violations (15)+(13) / applied",
        "mean duration [s]",
        "max duration [s]",
    ]);
    for e in &r.experiments {
        t.rows.push(vec![
            e.experiment.clone(),
            e.trials.to_string(),
            u(e.completed),
            f(e.mean_error_um, 2),
            f(e.max_error_um, 2),
            f(e.mean_speed_um_s, 2),
            f(e.mean_model_speed_um_s, 2),
            f(e.progress_speed_um_s, 2),
            clearance(e.min_rho_um, e.r_s_um, e.clearance_ok),
            compliance(e.bound_violations, e.increment_violations, e.applied_steps),
            f(e.mean_duration_s, 1),
            f(e.max_duration_s, 1),
        ]);
    }
    t
}

fn trial_table(r: &Report) -> Table {
    let mut t = Table::new(&[
        "experiment",
        "trial",
        tc::OUTCOME.name,
        "steps",
        "duration [s]",
        "mean err [µm]",
        "worst err [µm]",
        "mean ‖v‖ [µm/s]",
        "model ‖v‖ [µm/s]",
        "progress [µm/s]",
        "min ρ [µm]",
        "violations (15)+(13) / applied",
        "source",
    ]);
    for m in &r.trials {
        t.rows.push(vec![
            m.experiment.clone(),
            m.trial.to_string(),
            m.outcome.clone().unwrap_or_else(|| "–".into()),
            m.steps.to_string(),
            f(m.duration_s, 1),
            f(m.mean_error_um, 2),
            f(m.max_error_um, 2),
            f(m.mean_speed_um_s, 2),
            f(m.mean_model_speed_um_s, 2),
            f(m.progress_speed_um_s, 2),
            f(m.min_rho_um, 2),
            compliance(m.bound_violations, m.increment_violations, m.applied_steps),
            m.source.clone(),
        ]);
    }
    t
}

fn fit_table(r: &Report) -> Table {
    let mut t = Table::new(&[
        "axis",
        "direction",
        "points",
        "amplitudes × frequencies",
        "extreme v [µm/s]",
        "mean regression R²",
        "map",
        "degree (a, f)",
        "fitted points",
        "RMSE [µm/s]",
        "max |res| [µm/s]",
        "fit R²",
    ]);
    for q in &r.fits {
        t.rows.push(vec![
            q.axis.clone(),
            q.direction.clone(),
            q.points.to_string(),
            format!("{} × {}", q.amplitudes, q.frequencies),
            f(q.extreme_velocity_um_s, 2),
            f(q.mean_regression_r2, 4),
            q.map_source.clone().unwrap_or_else(|| "–".into()),
            q.degree.map_or("–".into(), |(a, b)| format!("({a}, {b})")),
            u(q.fitted_points),
            f(q.rmse_um_s, 3),
            f(q.max_abs_residual_um_s, 3),
            f(q.r2, 4),
        ]);
    }
    t
}

/// One line of the paper-versus-run comparison.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PaperRow {
    pub experiment: String,
    pub quantity: String,
    /// As stated in the paper (its pixel values are µm at the simulated 1 µm/px).
    pub paper: String,
    pub run: String,
}

/// The paper's reported results (§III, §VII; DESIGN §5) beside this run's, for the experiments
/// of the paper scripts (names `eight`, `obstacle_*`, `step`) and the y-axis map.
pub fn paper_rows(r: &Report) -> Vec<PaperRow> {
    let mut out = Vec::new();
    let mut row = |e: &str, q: &str, paper: &str, run: String| {
        out.push(PaperRow {
            experiment: e.into(),
            quantity: q.into(),
            paper: paper.into(),
            run,
        })
    };
    for e in &r.experiments {
        let name = e.experiment.to_ascii_lowercase();
        let viol = compliance(e.bound_violations, e.increment_violations, e.applied_steps);
        if name.contains("eight") {
            row(
                &e.experiment,
                "mean tracking error [µm]",
                "2.5",
                f(e.mean_error_um, 2),
            );
            row(
                &e.experiment,
                "worst tracking error [µm]",
                "< 10",
                f(e.max_error_um, 2),
            );
            row(
                &e.experiment,
                "mean speed ‖v‖ [µm/s]",
                "≈ 3",
                f(e.mean_speed_um_s, 2),
            );
        } else if name.contains("obstacle") {
            row(
                &e.experiment,
                "min ρ [µm]",
                "≥ 20 always",
                f(e.min_rho_um, 2),
            );
            row(
                &e.experiment,
                "completed trials",
                "10 of 10",
                format!("{} of {}", u(e.completed), e.trials),
            );
            row(
                &e.experiment,
                "input violations (15)+(13) / applied",
                "globally respected",
                viol,
            );
        } else if name.contains("step") {
            row(
                &e.experiment,
                "step completion time [s]",
                "≈ 33",
                f(e.mean_duration_s, 1),
            );
        }
    }
    for q in r.fits.iter().filter(|q| q.axis == "y") {
        let paper = if q.direction == "forward" {
            "17.23"
        } else {
            "-22.96"
        };
        row(
            &format!("map y {}", q.direction),
            "extreme velocity [µm/s]",
            paper,
            f(q.extreme_velocity_um_s, 2),
        );
    }
    out
}

/// The text `nanompc report` prints.
pub fn terminal_summary(r: &Report) -> String {
    let mut s = format!("run {}\n\n", r.run_id);
    if !r.experiments.is_empty() {
        s.push_str(&experiment_table(r).aligned());
        s.push('\n');
    }
    if !r.fits.is_empty() {
        s.push_str(&fit_table(r).aligned());
        s.push('\n');
    }
    for fig in &r.figures {
        let _ = writeln!(s, "Fig. {:>2}: {}", fig.id.number(), fig.png.display());
    }
    for n in &r.notes {
        let _ = writeln!(s, "note: {n}");
    }
    let _ = writeln!(s, "report: {}", r.markdown.display());
    s
}

/// Contents of `report.md`.
pub fn report_markdown(r: &Report, run: &RunData) -> String {
    let m = &run.manifest;
    let mut s = format!("# Report — run `{}`\n\n", m.run_id);
    let _ = writeln!(s, "- script: `{}`", m.script.path);
    let _ = writeln!(s, "- seed: {}", m.seed);
    if !m.params.is_empty() {
        let _ = writeln!(
            s,
            "- params: `{}`",
            serde_json::Value::Object(m.params.clone())
        );
    }
    let _ = writeln!(s, "- status: {}", m.status.as_str());
    let _ = writeln!(
        s,
        "- nanompc {} ({})",
        m.nanompc_version,
        m.git_revision.as_deref().unwrap_or("revision unknown")
    );
    let _ = writeln!(
        s,
        "- report generated {} by nanompc {}\n",
        jiff::Timestamp::now().strftime("%Y-%m-%dT%H:%M:%SZ"),
        env!("CARGO_PKG_VERSION")
    );
    s.push_str(
        "Metrics are computed from the tables: tracking error = distance of the true tip to the \
         path (`err_um`); mean ‖v‖ = true path length / duration (the paper's speed); model ‖v‖ \
         = time mean of `speed_um_s` (map at the applied inputs); progress = arclength advanced \
         / duration; min ρ over the true trajectory; input violations count applied steps \
         outside (15) plus increments beyond (13), over the applied (not stopped) steps.\n\n",
    );
    s.push_str("## Experiments\n\n");
    if r.experiments.is_empty() {
        s.push_str("No trials in this run.\n\n");
    } else {
        s.push_str(&experiment_table(r).markdown());
        s.push('\n');
    }
    if !r.trials.is_empty() {
        s.push_str("## Trials\n\n");
        s.push_str(&trial_table(r).markdown());
        s.push('\n');
    }
    s.push_str("## Sweep and velocity-map fit\n\n");
    if r.fits.is_empty() {
        s.push_str("No sweep in this run.\n\n");
    } else {
        s.push_str(&fit_table(r).markdown());
        s.push('\n');
    }
    let paper = paper_rows(r);
    if !paper.is_empty() {
        s.push_str("## Paper vs. this run\n\n");
        let mut t = Table::new(&["experiment", "quantity", "paper", "this run"]);
        for p in paper {
            t.rows.push(vec![p.experiment, p.quantity, p.paper, p.run]);
        }
        s.push_str(&t.markdown());
        s.push('\n');
    }
    s.push_str("## Figures\n\n");
    if r.figures.is_empty() {
        s.push_str("No figure could be drawn from this run's tables (see the notes).\n\n");
    }
    for fig in &r.figures {
        let name = fig
            .png
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let _ = writeln!(
            s,
            "### Fig. {} — {}\n\n![Fig. {}]({FIGURES_DIR}/{name})\n",
            fig.id.number(),
            fig.id.caption(),
            fig.id.number()
        );
    }
    if !r.notes.is_empty() {
        s.push_str("## Notes (skipped sections)\n\n");
        for n in &r.notes {
            let _ = writeln!(s, "- {n}");
        }
        s.push('\n');
    }
    s
}
