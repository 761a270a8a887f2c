//! Least-squares fitting of velocity maps to sweep rows (paper §III, "fitted by a polynomial
//! interpolation"): tensor-product polynomial in scaled variables, solved by SVD (never the
//! normal equations), degree fixed or chosen by k-fold cross-validation over operating points,
//! and the fit report (coefficients, RMSE, R², max residual, CV error per degree, residuals).

use super::error::FitError;
use super::poly::{Domain, Scale, VelocityMap, MAX_DEGREE};
use super::rows::{row_list, validate_and_group, Group, Point, SweepRow};
use super::set::MapSet;
use super::DEFAULT_DEAD_ZONE_V;
use crate::axis::{Axis, Direction};
use nalgebra::{DMatrix, DVector};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Smallest accepted ratio of the smallest to the largest singular value of the design matrix;
/// below it the points do not determine the polynomial (scaled monomials up to degree 3 on a
/// grid are far better conditioned than this).
const RANK_RCOND: f64 = 1e-10;

/// CV errors within this relative tolerance of the lowest count as ties (rounding level)...
const CV_TIE_REL: f64 = 1e-6;
/// ... or within this absolute one [µm/s], far below any position measurement: exact data
/// then selects the simplest exact degree instead of the one with the smallest rounding noise.
const CV_TIE_ABS_UM_S: f64 = 1e-9;

/// How the polynomial degree is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum DegreeSelection {
    /// Use exactly this degree (each ≤ 3).
    Fixed { deg_a: usize, deg_f: usize },
    /// k-fold cross-validation over candidates deg_a ∈ 1..=max_deg_a, deg_f ∈ 1..=max_deg_f
    /// (0 if the maximum is 0). Folds are sets of operating points (all repeats of a point in
    /// the same fold), assigned by a seeded shuffle. The candidate with the lowest CV RMSE wins;
    /// ties (within 1e-6 relative or 1e-9 µm/s) go to fewer coefficients.
    CrossValidation {
        max_deg_a: usize,
        max_deg_f: usize,
        folds: usize,
        seed: u64,
    },
}

/// Settings of a fit; recorded in the map file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FitSettings {
    pub degree: DegreeSelection,
    /// Rows with amplitude below this are in the dead zone: excluded from the fit, and the map
    /// is zero there [V].
    pub dead_zone_v: f64,
}

impl Default for FitSettings {
    fn default() -> Self {
        FitSettings {
            degree: DegreeSelection::CrossValidation {
                max_deg_a: MAX_DEGREE,
                max_deg_f: MAX_DEGREE,
                folds: 5,
                seed: 0,
            },
            dead_zone_v: DEFAULT_DEAD_ZONE_V,
        }
    }
}

impl FitSettings {
    /// A fixed degree with the default dead zone.
    pub fn fixed(deg_a: usize, deg_f: usize) -> FitSettings {
        FitSettings {
            degree: DegreeSelection::Fixed { deg_a, deg_f },
            dead_zone_v: DEFAULT_DEAD_ZONE_V,
        }
    }

    pub fn validate(&self) -> Result<(), FitError> {
        if !self.dead_zone_v.is_finite() || self.dead_zone_v < 0.0 {
            return Err(FitError::InvalidSettings {
                field: "dead_zone_v",
                reason: format!("{} is not a finite amplitude ≥ 0 V", self.dead_zone_v),
            });
        }
        let check_deg = |field, d: usize| {
            if d > MAX_DEGREE {
                Err(FitError::InvalidSettings {
                    field,
                    reason: format!("{d} exceeds the maximum degree {MAX_DEGREE}"),
                })
            } else {
                Ok(())
            }
        };
        match self.degree {
            DegreeSelection::Fixed { deg_a, deg_f } => {
                check_deg("deg_a", deg_a)?;
                check_deg("deg_f", deg_f)
            }
            DegreeSelection::CrossValidation {
                max_deg_a,
                max_deg_f,
                folds,
                ..
            } => {
                check_deg("max_deg_a", max_deg_a)?;
                check_deg("max_deg_f", max_deg_f)?;
                if folds < 2 {
                    return Err(FitError::InvalidSettings {
                        field: "folds",
                        reason: format!("{folds} folds; cross-validation needs at least 2"),
                    });
                }
                Ok(())
            }
        }
    }
}

/// How the degree of a map was decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    Fixed,
    CrossValidation,
}

/// Cross-validation result of one candidate degree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CvCandidate {
    pub deg_a: usize,
    pub deg_f: usize,
    /// RMSE of held-out predictions over all folds [µm/s]; None if not evaluable.
    pub cv_rmse_um_s: Option<f64>,
    /// Why the candidate could not be evaluated, if so.
    pub note: Option<String>,
    pub selected: bool,
}

/// Residual table row (`axis, direction, amplitude_v, frequency_hz, velocity_um_s, fitted_um_s,
/// residual_um_s`, plus the source row index). residual = measured − fitted.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ResidualRow {
    pub axis: Axis,
    pub direction: Direction,
    /// 0-based index of the sweep row.
    pub row: usize,
    pub amplitude_v: f64,
    pub frequency_hz: f64,
    pub velocity_um_s: f64,
    pub fitted_um_s: f64,
    pub residual_um_s: f64,
}

/// Coefficient table row: c_ij of u^i w^j (scaled) and d_ij of a^i f^j (raw units:
/// µm/s per V^i Hz^j).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CoefficientRow {
    pub axis: Axis,
    pub direction: Direction,
    pub power_a: usize,
    pub power_f: usize,
    pub coefficient_scaled_um_s: f64,
    pub coefficient_raw: f64,
}

/// Report of the fit of one map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    pub axis: Axis,
    pub direction: Direction,
    pub deg_a: usize,
    pub deg_f: usize,
    pub selection: Selection,
    pub domain: Domain,
    pub dead_zone_v: f64,
    /// c[i][j] of u^i w^j, u and w scaled to [−1, 1] over `domain`.
    pub coefficients_scaled: Vec<Vec<f64>>,
    /// d[i][j] of a^i f^j (a in V, f in Hz).
    pub coefficients_raw: Vec<Vec<f64>>,
    /// Rows used (above the dead zone).
    pub n_points: usize,
    /// Rows excluded because their amplitude is below the dead zone.
    pub n_dead_zone_rows: usize,
    pub rmse_um_s: f64,
    pub r2: f64,
    pub max_abs_residual_um_s: f64,
    /// One entry per candidate (empty for a fixed degree).
    pub cv: Vec<CvCandidate>,
    pub residuals: Vec<ResidualRow>,
}

impl FitReport {
    pub fn coefficient_rows(&self) -> Vec<CoefficientRow> {
        let mut out = Vec::new();
        for i in 0..=self.deg_a {
            for j in 0..=self.deg_f {
                out.push(CoefficientRow {
                    axis: self.axis,
                    direction: self.direction,
                    power_a: i,
                    power_f: j,
                    coefficient_scaled_um_s: self.coefficients_scaled[i][j],
                    coefficient_raw: self.coefficients_raw[i][j],
                });
            }
        }
        out
    }
}

/// Maps and reports of a whole sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct FitOutcome {
    pub maps: MapSet,
    /// One report per fitted (axis, direction), sorted by axis then direction.
    pub reports: Vec<FitReport>,
    pub settings: FitSettings,
}

impl FitOutcome {
    /// All residual rows, report by report.
    pub fn residual_rows(&self) -> Vec<ResidualRow> {
        self.reports
            .iter()
            .flat_map(|r| r.residuals.iter().copied())
            .collect()
    }
    /// All coefficient rows.
    pub fn coefficient_rows(&self) -> Vec<CoefficientRow> {
        self.reports
            .iter()
            .flat_map(|r| r.coefficient_rows())
            .collect()
    }
}

/// Fits one map per (axis, direction) present in the rows. Rows are validated first (labels,
/// finite values, ranges); errors name the column and the 0-based row index.
pub fn fit_sweep(rows: &[SweepRow], settings: &FitSettings) -> Result<FitOutcome, FitError> {
    settings.validate()?;
    let groups = validate_and_group(rows)?;
    let mut maps = MapSet::new();
    let mut reports = Vec::with_capacity(groups.len());
    for g in &groups {
        let (map, report) = fit_points(g, settings)?;
        maps.insert(map);
        reports.push(report);
    }
    Ok(FitOutcome {
        maps,
        reports,
        settings: *settings,
    })
}

/// Fits one map from column slices of equal length (row i = element i of each slice). Errors
/// name the column and the row.
pub fn fit_group(
    axis: Axis,
    direction: Direction,
    amplitude_v: &[f64],
    frequency_hz: &[f64],
    velocity_um_s: &[f64],
    settings: &FitSettings,
) -> Result<(VelocityMap, FitReport), FitError> {
    settings.validate()?;
    let n = amplitude_v.len();
    for (column, len) in [
        ("frequency_hz", frequency_hz.len()),
        ("velocity_um_s", velocity_um_s.len()),
    ] {
        if len != n {
            return Err(FitError::ColumnLength {
                column,
                len,
                reference: "amplitude_v",
                expected: n,
            });
        }
    }
    if n == 0 {
        return Err(FitError::NoRows);
    }
    let mut points = Vec::with_capacity(n);
    for k in 0..n {
        for (column, value) in [
            ("amplitude_v", amplitude_v[k]),
            ("frequency_hz", frequency_hz[k]),
            ("velocity_um_s", velocity_um_s[k]),
        ] {
            if !value.is_finite() {
                return Err(FitError::NonFinite {
                    column,
                    row: k,
                    value,
                });
            }
        }
        if amplitude_v[k] < 0.0 {
            return Err(FitError::OutOfRange {
                column: "amplitude_v",
                row: k,
                value: amplitude_v[k],
                allowed: "≥ 0 V".into(),
            });
        }
        if frequency_hz[k] <= 0.0 {
            return Err(FitError::OutOfRange {
                column: "frequency_hz",
                row: k,
                value: frequency_hz[k],
                allowed: "> 0 Hz".into(),
            });
        }
        points.push(Point {
            row: k,
            amplitude_v: amplitude_v[k],
            frequency_hz: frequency_hz[k],
            velocity_um_s: velocity_um_s[k],
        });
    }
    fit_points(
        &Group {
            axis,
            direction,
            points,
        },
        settings,
    )
}

fn fit_points(group: &Group, settings: &FitSettings) -> Result<(VelocityMap, FitReport), FitError> {
    let (axis, direction) = (group.axis, group.direction);
    let used: Vec<Point> = group
        .points
        .iter()
        .copied()
        .filter(|p| p.amplitude_v >= settings.dead_zone_v)
        .collect();
    let n_dead = group.points.len() - used.len();
    // Sign convention: forward positive, backward negative (on average over the group).
    if !used.is_empty() {
        let mean = used.iter().map(|p| p.velocity_um_s).sum::<f64>() / used.len() as f64;
        if direction.sign() * mean < 0.0 {
            return Err(FitError::SignConvention {
                axis,
                direction,
                mean_um_s: mean,
                rows: row_list(&used),
            });
        }
    }
    let (deg_a, deg_f, selection, cv) = match settings.degree {
        DegreeSelection::Fixed { deg_a, deg_f } => {
            check_enough(axis, direction, &used, deg_a, deg_f)?;
            (deg_a, deg_f, Selection::Fixed, Vec::new())
        }
        DegreeSelection::CrossValidation {
            max_deg_a,
            max_deg_f,
            folds,
            seed,
        } => {
            // The smallest candidate must be fittable on all points; report it otherwise.
            let (min_a, min_f) = (max_deg_a.min(1), max_deg_f.min(1));
            check_enough(axis, direction, &used, min_a, min_f)?;
            let cv = cross_validate(&used, max_deg_a, max_deg_f, folds, seed);
            // Candidates are ordered by coefficient count: the first within the tie tolerance
            // of the lowest CV error wins.
            let lowest = cv
                .iter()
                .filter_map(|c| c.cv_rmse_um_s)
                .fold(f64::INFINITY, f64::min);
            let best = cv.iter().find_map(|c| {
                c.cv_rmse_um_s
                    .filter(|&e| e <= lowest * (1.0 + CV_TIE_REL) + CV_TIE_ABS_UM_S)
                    .map(|e| (c.deg_a, c.deg_f, e))
            });
            let Some((da, df, _)) = best else {
                return Err(FitError::NoCandidate {
                    axis,
                    direction,
                    reason: cv
                        .iter()
                        .filter_map(|c| c.note.clone())
                        .next()
                        .unwrap_or_else(|| "no candidates".into()),
                });
            };
            let cv = cv
                .into_iter()
                .map(|mut c| {
                    c.selected = c.deg_a == da && c.deg_f == df;
                    c
                })
                .collect();
            // A candidate evaluable in every fold is also fittable on all points.
            check_enough(axis, direction, &used, da, df)?;
            (da, df, Selection::CrossValidation, cv)
        }
    };
    let domain = domain_of(&used);
    let sa = Scale::new(domain.amplitude_min_v, domain.amplitude_max_v);
    let sf = Scale::new(domain.frequency_min_hz, domain.frequency_max_hz);
    let refs: Vec<&Point> = used.iter().collect();
    let c = solve_ls(&refs, deg_a, deg_f, &sa, &sf).ok_or(FitError::RankDeficient {
        axis,
        direction,
        deg_a,
        deg_f,
    })?;
    let map = VelocityMap::new(axis, direction, &c, domain, settings.dead_zone_v)?;
    let residuals: Vec<ResidualRow> = used
        .iter()
        .map(|p| {
            let fitted = map.velocity_um_s(p.amplitude_v, p.frequency_hz);
            ResidualRow {
                axis,
                direction,
                row: p.row,
                amplitude_v: p.amplitude_v,
                frequency_hz: p.frequency_hz,
                velocity_um_s: p.velocity_um_s,
                fitted_um_s: fitted,
                residual_um_s: p.velocity_um_s - fitted,
            }
        })
        .collect();
    let n = residuals.len() as f64;
    let ssr: f64 = residuals.iter().map(|r| r.residual_um_s.powi(2)).sum();
    let mean = used.iter().map(|p| p.velocity_um_s).sum::<f64>() / n;
    let sst: f64 = used.iter().map(|p| (p.velocity_um_s - mean).powi(2)).sum();
    // R² = 1 − SSR/SST; a constant sample fitted exactly counts as R² = 1.
    let r2 = if sst > 0.0 {
        1.0 - ssr / sst
    } else if ssr == 0.0 {
        1.0
    } else {
        0.0
    };
    let report = FitReport {
        axis,
        direction,
        deg_a,
        deg_f,
        selection,
        domain,
        dead_zone_v: settings.dead_zone_v,
        coefficients_scaled: map.coefficients(),
        coefficients_raw: map.raw_coefficients(),
        n_points: used.len(),
        n_dead_zone_rows: n_dead,
        rmse_um_s: (ssr / n).sqrt(),
        r2,
        max_abs_residual_um_s: residuals
            .iter()
            .map(|r| r.residual_um_s.abs())
            .fold(0.0, f64::max),
        cv,
        residuals,
    };
    Ok((map, report))
}

fn distinct(mut xs: Vec<f64>) -> usize {
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    xs.len()
}

/// Enough points and distinct values for a degree (and ≥ 2 distinct values per variable for the
/// scaled domain).
fn check_enough(
    axis: Axis,
    direction: Direction,
    points: &[Point],
    deg_a: usize,
    deg_f: usize,
) -> Result<(), FitError> {
    let too_few = |column, what, found, needed| FitError::TooFewPoints {
        axis,
        direction,
        deg_a,
        deg_f,
        column,
        what,
        found,
        needed,
        rows: row_list(points),
    };
    let na = distinct(points.iter().map(|p| p.amplitude_v).collect());
    let nf = distinct(points.iter().map(|p| p.frequency_hz).collect());
    let need_a = (deg_a + 1).max(2);
    let need_f = (deg_f + 1).max(2);
    if na < need_a {
        return Err(too_few("amplitude_v", "distinct values", na, need_a));
    }
    if nf < need_f {
        return Err(too_few("frequency_hz", "distinct values", nf, need_f));
    }
    let m = (deg_a + 1) * (deg_f + 1);
    if points.len() < m {
        return Err(too_few("velocity_um_s", "points", points.len(), m));
    }
    Ok(())
}

fn domain_of(points: &[Point]) -> Domain {
    let mut d = Domain {
        amplitude_min_v: f64::INFINITY,
        amplitude_max_v: f64::NEG_INFINITY,
        frequency_min_hz: f64::INFINITY,
        frequency_max_hz: f64::NEG_INFINITY,
    };
    for p in points {
        d.amplitude_min_v = d.amplitude_min_v.min(p.amplitude_v);
        d.amplitude_max_v = d.amplitude_max_v.max(p.amplitude_v);
        d.frequency_min_hz = d.frequency_min_hz.min(p.frequency_hz);
        d.frequency_max_hz = d.frequency_max_hz.max(p.frequency_hz);
    }
    d
}

/// Least squares Σ_ij c_ij u^i w^j ≈ v by SVD of the design matrix; None if rank deficient.
fn solve_ls(
    points: &[&Point],
    deg_a: usize,
    deg_f: usize,
    sa: &Scale,
    sf: &Scale,
) -> Option<Vec<Vec<f64>>> {
    let m = (deg_a + 1) * (deg_f + 1);
    let n = points.len();
    if n < m {
        return None;
    }
    let mut a = DMatrix::<f64>::zeros(n, m);
    let mut b = DVector::<f64>::zeros(n);
    for (r, p) in points.iter().enumerate() {
        let u = sa.apply(p.amplitude_v);
        let w = sf.apply(p.frequency_hz);
        let mut ui = 1.0;
        for i in 0..=deg_a {
            let mut wj = 1.0;
            for j in 0..=deg_f {
                a[(r, i * (deg_f + 1) + j)] = ui * wj;
                wj *= w;
            }
            ui *= u;
        }
        b[r] = p.velocity_um_s;
    }
    let svd = a.svd(true, true);
    let s = &svd.singular_values;
    let (smax, smin) = (s.max(), s.min());
    if !(smax > 0.0) || smin <= RANK_RCOND * smax {
        return None;
    }
    let x = svd.solve(&b, 0.0).ok()?;
    Some(
        (0..=deg_a)
            .map(|i| (0..=deg_f).map(|j| x[i * (deg_f + 1) + j]).collect())
            .collect(),
    )
}

fn cross_validate(
    points: &[Point],
    max_deg_a: usize,
    max_deg_f: usize,
    folds: usize,
    seed: u64,
) -> Vec<CvCandidate> {
    // Folds over operating points, so repeats of a point are never split between train and test.
    let mut ops: Vec<(f64, f64)> = points
        .iter()
        .map(|p| (p.amplitude_v, p.frequency_hz))
        .collect();
    ops.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.total_cmp(&y.1)));
    ops.dedup();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    ops.shuffle(&mut rng);
    let k = folds.min(ops.len()).max(1);
    let fold_of = |p: &Point| {
        ops.iter()
            .position(|&(a, f)| a == p.amplitude_v && f == p.frequency_hz)
            .map(|i| i % k)
            .unwrap_or(0)
    };
    let fold: Vec<usize> = points.iter().map(fold_of).collect();
    let domain = domain_of(points);
    let sa = Scale::new(domain.amplitude_min_v, domain.amplitude_max_v);
    let sf = Scale::new(domain.frequency_min_hz, domain.frequency_max_hz);
    let mut candidates: Vec<(usize, usize)> = Vec::new();
    for da in max_deg_a.min(1)..=max_deg_a {
        for df in max_deg_f.min(1)..=max_deg_f {
            candidates.push((da, df));
        }
    }
    // Fewer coefficients first, so that exact ties go to the simpler model.
    candidates.sort_by_key(|&(da, df)| ((da + 1) * (df + 1), da));
    candidates
        .into_iter()
        .map(|(da, df)| {
            let mut sse = 0.0;
            let mut count = 0usize;
            let mut note = None;
            for fi in 0..k {
                let train: Vec<&Point> = points
                    .iter()
                    .zip(&fold)
                    .filter(|(_, &f)| f != fi)
                    .map(|(p, _)| p)
                    .collect();
                let test = points.iter().zip(&fold).filter(|(_, &f)| f == fi);
                let enough = distinct(train.iter().map(|p| p.amplitude_v).collect()) > da
                    && distinct(train.iter().map(|p| p.frequency_hz).collect()) > df;
                let coeffs = if enough {
                    solve_ls(&train, da, df, &sa, &sf)
                } else {
                    None
                };
                let Some(c) = coeffs else {
                    note = Some(format!(
                        "degree ({da}, {df}): fold {fi} leaves too few or degenerate training points"
                    ));
                    break;
                };
                let map = match VelocityMap::new(Axis::X, Direction::Forward, &c, domain, 0.0) {
                    Ok(m) => m,
                    Err(e) => {
                        note = Some(format!("degree ({da}, {df}): fold {fi}: {e}"));
                        break;
                    }
                };
                for (p, _) in test {
                    let e = p.velocity_um_s - map.polynomial_um_s(p.amplitude_v, p.frequency_hz);
                    sse += e * e;
                    count += 1;
                }
            }
            CvCandidate {
                deg_a: da,
                deg_f: df,
                cv_rmse_um_s: if note.is_none() && count > 0 {
                    Some((sse / count as f64).sqrt())
                } else {
                    None
                },
                note,
                selected: false,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A degree-(1,2) truth is recovered to rounding by an exact-degree fit.
    const EXACT_FIT_TOL_UM_S: f64 = 1e-9;

    fn truth(a: f64, f: f64) -> f64 {
        0.012 * (a - 10.0) * f * (1.0 - 0.01 * f)
    }

    fn grid_rows(dir: Direction, noise: impl Fn(usize) -> f64) -> Vec<SweepRow> {
        let mut rows = Vec::new();
        for &a in &[35.0, 40.0, 60.0, 80.0, 90.0] {
            for &f in &[1.0, 3.0, 5.0, 7.0, 9.0, 11.0, 13.0, 15.0, 17.0, 19.0, 20.0] {
                let k = rows.len();
                rows.push(SweepRow::new(
                    Axis::Y,
                    dir,
                    a,
                    f,
                    0,
                    dir.sign() * truth(a, f) + noise(k),
                    0.01,
                    0.99,
                    50,
                    10.0,
                    "truth",
                ));
            }
        }
        rows
    }

    #[test]
    fn exact_degree_recovers_polynomial_and_cv_picks_it() {
        let rows = grid_rows(Direction::Backward, |_| 0.0);
        let out = fit_sweep(&rows, &FitSettings::fixed(1, 2)).unwrap();
        let r = &out.reports[0];
        assert!(r.rmse_um_s < EXACT_FIT_TOL_UM_S, "{}", r.rmse_um_s);
        assert!((r.r2 - 1.0).abs() < 1e-12);
        let m = out.maps.get(Axis::Y, Direction::Backward).unwrap();
        for &(a, f) in &[(37.0, 2.0), (85.0, 18.0)] {
            assert!((m.velocity_um_s(a, f) + truth(a, f)).abs() < EXACT_FIT_TOL_UM_S);
        }
        // Exact data under CV: the simplest exact degree, not the one with least rounding.
        let cv = fit_sweep(&rows, &FitSettings::default()).unwrap();
        assert_eq!((cv.reports[0].deg_a, cv.reports[0].deg_f), (1, 2));
        // Raw coefficients of −0.012(a − 10) f (1 − 0.01 f): d[1][1] = −0.012.
        assert!(
            (r.coefficients_raw[1][1] + 0.012).abs() < 1e-9,
            "{:?}",
            r.coefficients_raw
        );

        // Small deterministic noise: CV must not pick a degree lacking the f² term.
        let noisy = grid_rows(Direction::Forward, |k| {
            0.02 * ((k * 7919) % 13) as f64 / 13.0 - 0.01
        });
        let out = fit_sweep(&noisy, &FitSettings::default()).unwrap();
        let r = &out.reports[0];
        assert_eq!(r.selection, Selection::CrossValidation);
        assert_eq!(r.cv.len(), 9);
        assert_eq!(r.cv.iter().filter(|c| c.selected).count(), 1);
        assert!(
            r.deg_a >= 1 && r.deg_f >= 2,
            "picked ({}, {})",
            r.deg_a,
            r.deg_f
        );
        let best =
            r.cv.iter()
                .filter_map(|c| c.cv_rmse_um_s)
                .fold(f64::INFINITY, f64::min);
        let sel = r.cv.iter().find(|c| c.selected).unwrap();
        assert_eq!(sel.cv_rmse_um_s, Some(best));
        assert_eq!(r.residuals.len(), 55);
        assert_eq!(r.coefficient_rows().len(), (r.deg_a + 1) * (r.deg_f + 1));
    }

    #[test]
    fn dead_zone_rows_are_excluded_and_errors_are_clear() {
        let mut rows = grid_rows(Direction::Forward, |_| 0.0);
        rows.push(SweepRow::new(
            Axis::Y,
            Direction::Forward,
            20.0,
            5.0,
            0,
            0.0,
            0.0,
            1.0,
            10,
            10.0,
            "truth",
        ));
        let out = fit_sweep(&rows, &FitSettings::fixed(1, 2)).unwrap();
        assert_eq!(out.reports[0].n_dead_zone_rows, 1);
        assert_eq!(out.reports[0].domain.amplitude_min_v, 35.0);

        // Too few points for the degree: names the column.
        let few: Vec<SweepRow> = rows
            .iter()
            .filter(|r| r.amplitude_v <= 40.0)
            .cloned()
            .collect();
        let e = fit_sweep(&few, &FitSettings::fixed(2, 1))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("column `amplitude_v` has 2 distinct values"),
            "{e}"
        );
        assert!(e.contains("at least 3 needed"), "{e}");

        // Magnitudes given for a backward sweep violate the sign convention.
        let mut bad = grid_rows(Direction::Backward, |_| 0.0);
        for r in &mut bad {
            r.velocity_um_s = r.velocity_um_s.abs();
        }
        let e = fit_sweep(&bad, &FitSettings::default()).unwrap_err();
        assert!(matches!(e, FitError::SignConvention { .. }), "{e}");

        let e = fit_sweep(&rows, &FitSettings::fixed(4, 1))
            .unwrap_err()
            .to_string();
        assert!(e.contains("`deg_a`"), "{e}");
    }

    #[test]
    fn column_entry_validates_lengths_and_values() {
        let a = [40.0, 60.0, 80.0, 40.0, 60.0, 80.0];
        let f = [5.0, 5.0, 5.0, 10.0, 10.0, 10.0];
        let v: Vec<f64> = a.iter().zip(&f).map(|(a, f)| truth(*a, *f)).collect();
        let (m, r) = fit_group(
            Axis::X,
            Direction::Forward,
            &a,
            &f,
            &v,
            &FitSettings::fixed(1, 1),
        )
        .unwrap();
        assert_eq!(m.degree(), (1, 1));
        assert_eq!(r.n_points, 6);
        let e = fit_group(
            Axis::X,
            Direction::Forward,
            &a,
            &f[..5],
            &v,
            &FitSettings::fixed(1, 1),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("frequency_hz") && e.contains("5 rows"), "{e}");
        let mut vv = v.clone();
        vv[4] = f64::NAN;
        let e = fit_group(
            Axis::X,
            Direction::Forward,
            &a,
            &f,
            &vv,
            &FitSettings::fixed(1, 1),
        )
        .unwrap_err()
        .to_string();
        assert_eq!(e, "column `velocity_um_s`, row 4: value NaN is not finite");
    }

    #[test]
    fn cv_is_deterministic_per_seed() {
        let rows = grid_rows(Direction::Forward, |k| 0.05 * ((k * 31) % 7) as f64 / 7.0);
        let a = fit_sweep(&rows, &FitSettings::default()).unwrap();
        let b = fit_sweep(&rows, &FitSettings::default()).unwrap();
        assert_eq!(a.reports, b.reports);
    }
}
