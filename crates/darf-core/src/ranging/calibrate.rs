//! Fitting the five distance models of SPEC §2.5 to a user's samples, the thesis's error
//! table, and the calibration file the `calibrated` ranging method reads.
//!
//! Linear and quadratic models are linear in their coefficients: ordinary least squares.
//! The exponential, logarithmic and power models are fitted on their linearisation
//! (`ln d` against `x`, `d` against `ln x`, `ln d` against `ln x`), which minimises the error of
//! the logarithm rather than of the metres, then refined by Gauss–Newton on the metres.

use std::io::Read;
use std::path::Path;

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use super::model::DistanceModel;

/// One calibration sample: an object's relative depth (SPEC §2.4) and its true distance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub relative_depth: f64,
    pub distance_m: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub class: Option<String>,
    /// Line in the CSV file (1-based, the header is line 1); 0 when not from a file.
    #[serde(skip)]
    pub line: usize,
}

/// Reads a samples CSV: header with `relative_depth` and `distance_m`, optionally `class`.
pub fn read_samples(path: &Path) -> Result<Vec<Sample>> {
    let file = std::fs::File::open(path).map_err(|source| Error::Io { path: path.to_owned(), error: source })?;
    parse_samples(file, path)
}

/// Parses samples CSV text; `path` names the file in errors.
pub fn parse_samples(reader: impl Read, path: &Path) -> Result<Vec<Sample>> {
    let bad = |line: usize, detail: String| Error::Parse { path: path.to_owned(), line, detail };
    let mut csv = csv::ReaderBuilder::new().trim(csv::Trim::All).flexible(false).from_reader(reader);
    let headers = csv.headers().map_err(|e| bad(1, format!("cannot read the header: {e}")))?.clone();
    let column = |name: &str| headers.iter().position(|h| h == name);
    let (Some(xi), Some(di)) = (column("relative_depth"), column("distance_m")) else {
        return Err(bad(1, format!("the header needs columns relative_depth and distance_m (optional: class), found `{}`", headers.iter().collect::<Vec<_>>().join(","))));
    };
    let ci = column("class");
    let mut samples = Vec::new();
    for record in csv.records() {
        let record = record.map_err(|e| {
            let line = e.position().map_or(0, |p| p.line() as usize);
            bad(line, e.to_string())
        })?;
        let line = record.position().map_or(0, |p| p.line() as usize);
        let number = |i: usize, name: &str| {
            let text = record.get(i).unwrap_or("");
            text.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(line, format!("{name} `{text}` is not a number")))
        };
        let relative_depth = number(xi, "relative_depth")?;
        let distance_m = number(di, "distance_m")?;
        if distance_m <= 0.0 {
            return Err(bad(line, format!("distance_m must be positive, got {distance_m}")));
        }
        let class = ci.and_then(|i| record.get(i)).filter(|c| !c.is_empty()).map(str::to_owned);
        samples.push(Sample { relative_depth, distance_m, class, line });
    }
    if samples.is_empty() {
        return Err(bad(1, "no samples after the header".into()));
    }
    Ok(samples)
}

/// Writes samples as CSV with the header `relative_depth,distance_m,class`.
pub fn write_samples(writer: impl std::io::Write, samples: &[Sample]) -> std::io::Result<()> {
    let mut csv = csv::Writer::from_writer(writer);
    csv.write_record(["relative_depth", "distance_m", "class"])?;
    for s in samples {
        csv.write_record([format!("{:.6}", s.relative_depth), format!("{:.3}", s.distance_m), s.class.clone().unwrap_or_default()])?;
    }
    csv.flush()
}

/// One model fitted to samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fit {
    pub model: DistanceModel,
    pub coefficients: Vec<f64>,
    /// Coefficient of determination on the metres.
    pub r2: f64,
}

/// Fits one model; too few samples, or a sample the model cannot take (`ln` of a
/// non-positive relative depth), is an error naming its line.
pub fn fit(model: DistanceModel, samples: &[Sample], path: &Path) -> Result<Fit> {
    let need = model.arity();
    if samples.len() < need {
        let line = samples.last().map_or(1, |s| s.line);
        return Err(Error::Parse {
            path: path.to_owned(),
            line,
            detail: format!("{} sample(s) end here; the {} model needs at least {need}", samples.len(), model.as_str()),
        });
    }
    if matches!(model, DistanceModel::Logarithmic | DistanceModel::Power) {
        if let Some(s) = samples.iter().find(|s| s.relative_depth <= 0.0) {
            return Err(Error::Parse {
                path: path.to_owned(),
                line: s.line,
                detail: format!("relative_depth {} is not positive; the {} model takes its logarithm", s.relative_depth, model.as_str()),
            });
        }
    }
    let singular = || Error::Config(format!("{}: the samples do not determine the {} model (all at one relative depth?)", path.display(), model.as_str()));
    let xs: Vec<f64> = samples.iter().map(|s| s.relative_depth).collect();
    let ds: Vec<f64> = samples.iter().map(|s| s.distance_m).collect();
    let coefficients = match model {
        DistanceModel::Linear => least_squares(&xs, &ds, |x| vec![x, 1.0]).ok_or_else(singular)?,
        DistanceModel::Polynomial => least_squares(&xs, &ds, |x| vec![x * x, x, 1.0]).ok_or_else(singular)?,
        DistanceModel::Logarithmic => {
            let start = least_squares(&xs, &ds, |x| vec![1.0, x.ln()]).ok_or_else(singular)?;
            gauss_newton(model, &xs, &ds, start)
        }
        DistanceModel::Exponential => {
            let logs: Vec<f64> = ds.iter().map(|d| d.ln()).collect();
            let c = least_squares(&xs, &logs, |x| vec![1.0, x]).ok_or_else(singular)?;
            gauss_newton(model, &xs, &ds, vec![c[0].exp(), c[1]])
        }
        DistanceModel::Power => {
            let lx: Vec<f64> = xs.iter().map(|x| x.ln()).collect();
            let logs: Vec<f64> = ds.iter().map(|d| d.ln()).collect();
            let c = least_squares(&lx, &logs, |x| vec![1.0, x]).ok_or_else(singular)?;
            gauss_newton(model, &xs, &ds, vec![c[0].exp(), c[1]])
        }
    };
    if coefficients.iter().any(|c| !c.is_finite()) {
        return Err(singular());
    }
    let mean = ds.iter().sum::<f64>() / ds.len() as f64;
    let ss_tot: f64 = ds.iter().map(|d| (d - mean).powi(2)).sum();
    let ss_res = sse(model, &coefficients, &xs, &ds);
    let r2 = if ss_tot > 0.0 { 1.0 - ss_res / ss_tot } else { f64::NAN };
    Ok(Fit { model, coefficients, r2 })
}

/// Least squares of `y ≈ row(x)·c` through the SVD; `None` when rank-deficient.
fn least_squares(xs: &[f64], ys: &[f64], row: impl Fn(f64) -> Vec<f64>) -> Option<Vec<f64>> {
    let rows: Vec<Vec<f64>> = xs.iter().map(|&x| row(x)).collect();
    let k = rows.first()?.len();
    let a = DMatrix::from_fn(rows.len(), k, |i, j| rows[i][j]);
    let b = DVector::from_column_slice(ys);
    let svd = a.svd(true, true);
    if svd.rank(1e-10 * svd.singular_values.max()) < k {
        return None;
    }
    let c = svd.solve(&b, 1e-12).ok()?;
    Some(c.iter().copied().collect())
}

fn sse(model: DistanceModel, c: &[f64], xs: &[f64], ds: &[f64]) -> f64 {
    xs.iter().zip(ds).map(|(&x, &d)| (model.eval(c, x) - d).powi(2)).sum()
}

/// Partial derivatives of the two-coefficient nonlinear models at `x`.
fn jacobian_row(model: DistanceModel, c: &[f64], x: f64) -> [f64; 2] {
    match model {
        DistanceModel::Exponential => {
            let e = (c[1] * x).exp();
            [e, c[0] * x * e]
        }
        DistanceModel::Power => {
            let p = x.powf(c[1]);
            [p, c[0] * p * x.ln()]
        }
        _ => [1.0, x.ln()], // logarithmic
    }
}

/// Gauss–Newton on the metres from `start`, halving steps that do not lower the error.
fn gauss_newton(model: DistanceModel, xs: &[f64], ds: &[f64], start: Vec<f64>) -> Vec<f64> {
    let mut c = start;
    let mut err = sse(model, &c, xs, ds);
    for _ in 0..100 {
        let j = DMatrix::from_fn(xs.len(), 2, |i, k| jacobian_row(model, &c, xs[i])[k]);
        let r = DVector::from_iterator(xs.len(), xs.iter().zip(ds).map(|(&x, &d)| d - model.eval(&c, x)));
        let Ok(step) = j.svd(true, true).solve(&r, 1e-14) else { break };
        let mut t = 1.0;
        let mut improved = false;
        while t > 1e-6 {
            let trial = vec![c[0] + t * step[0], c[1] + t * step[1]];
            let e = sse(model, &trial, xs, ds);
            if e.is_finite() && e < err {
                let done = (err - e) <= 1e-15 * err.max(1e-300);
                c = trial;
                err = e;
                improved = !done;
                break;
            }
            t *= 0.5;
        }
        if !improved {
            break;
        }
    }
    c
}

/// The thesis's table: mean % error per true-distance group, and their average.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelReport {
    pub fit: Fit,
    /// Mean absolute % error per group (`None` for a group without samples).
    pub group_error_pct: Vec<Option<f64>>,
    /// Average of the groups' errors, as the thesis reports it.
    pub average_error_pct: f64,
}

/// All five models on one set of samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationReport {
    /// Group names: each true distance when there are few (as the thesis's 2, 3, 4, 5 m), else range bins.
    pub groups: Vec<String>,
    pub group_sizes: Vec<usize>,
    pub models: Vec<ModelReport>,
    /// Index into `models` of the lowest average error.
    pub best: usize,
    pub samples: usize,
}

/// At most this many distinct true distances are grouped one by one.
const MAX_DISTANCE_GROUPS: usize = 8;

/// The distance bins of KITTI-style evaluations, metres.
pub const RANGE_BINS: [(f64, f64, &str); 4] =
    [(0.0, 10.0, "0-10"), (10.0, 20.0, "10-20"), (20.0, 40.0, "20-40"), (40.0, f64::INFINITY, "40+")];

/// Fits all five models and tabulates their errors; any model that cannot be fitted is an error.
pub fn calibrate(samples: &[Sample], path: &Path) -> Result<CalibrationReport> {
    let mut distinct: Vec<f64> = samples.iter().map(|s| (s.distance_m * 100.0).round() / 100.0).collect();
    distinct.sort_by(f64::total_cmp);
    distinct.dedup();
    let per_distance = distinct.len() <= MAX_DISTANCE_GROUPS;
    let group_of = |d: f64| -> usize {
        if per_distance {
            let r = (d * 100.0).round() / 100.0;
            distinct.iter().position(|&v| v == r).unwrap_or(0)
        } else {
            RANGE_BINS.iter().position(|&(lo, hi, _)| d >= lo && d < hi).unwrap_or(RANGE_BINS.len() - 1)
        }
    };
    let groups: Vec<String> = if per_distance {
        distinct.iter().map(|d| format!("{d} m")).collect()
    } else {
        RANGE_BINS.iter().map(|b| format!("{} m", b.2)).collect()
    };
    let mut group_sizes = vec![0usize; groups.len()];
    for s in samples {
        group_sizes[group_of(s.distance_m)] += 1;
    }
    let mut models = Vec::new();
    for model in DistanceModel::ALL {
        let fit = fit(model, samples, path)?;
        let mut sums = vec![0.0; groups.len()];
        for s in samples {
            let predicted = model.eval(&fit.coefficients, s.relative_depth);
            sums[group_of(s.distance_m)] += 100.0 * (predicted - s.distance_m).abs() / s.distance_m;
        }
        let group_error_pct: Vec<Option<f64>> =
            sums.iter().zip(&group_sizes).map(|(&s, &n)| (n > 0).then(|| s / n as f64)).collect();
        let filled: Vec<f64> = group_error_pct.iter().flatten().copied().collect();
        let average_error_pct = filled.iter().sum::<f64>() / filled.len().max(1) as f64;
        models.push(ModelReport { fit, group_error_pct, average_error_pct });
    }
    let best = (0..models.len())
        .min_by(|&a, &b| models[a].average_error_pct.total_cmp(&models[b].average_error_pct))
        .unwrap_or(0);
    Ok(CalibrationReport { groups, group_sizes, models, best, samples: samples.len() })
}

impl CalibrationReport {
    /// The table as text, in the thesis's layout.
    pub fn table(&self) -> String {
        let mut out = String::new();
        let sizes: Vec<String> = self.groups.iter().zip(&self.group_sizes).map(|(g, n)| format!("{g} (n={n})")).collect();
        out.push_str(&format!("{} samples; % error per true distance: {}\n", self.samples, sizes.join(", ")));
        out.push_str(&format!("{:<12} {:<44} {:>7}", "model", "equation", "R²"));
        for g in &self.groups {
            out.push_str(&format!(" {g:>9}"));
        }
        out.push_str(&format!(" {:>9}\n", "average"));
        for (i, m) in self.models.iter().enumerate() {
            out.push_str(&format!("{:<12} {:<44} {:>7.4}", m.fit.model.as_str(), equation(m.fit.model, &m.fit.coefficients), m.fit.r2));
            for e in &m.group_error_pct {
                match e {
                    Some(e) => out.push_str(&format!(" {e:>8.2}%")),
                    None => out.push_str(&format!(" {:>9}", "–")),
                }
            }
            out.push_str(&format!(" {:>8.2}%{}\n", m.average_error_pct, if i == self.best { "  ← best" } else { "" }));
        }
        out
    }

    /// The calibration file's content for the best model.
    pub fn calibration(&self) -> Calibration {
        let best = &self.models[self.best];
        Calibration {
            model: best.fit.model,
            coefficients: best.fit.coefficients.clone(),
            samples: self.samples,
            fits: self
                .models
                .iter()
                .map(|m| FitSummary {
                    model: m.fit.model,
                    coefficients: m.fit.coefficients.clone(),
                    r2: m.fit.r2,
                    average_error_pct: m.average_error_pct,
                })
                .collect(),
        }
    }
}

/// A model's equation with its coefficients, as SPEC §2.5 writes it.
pub fn equation(model: DistanceModel, c: &[f64]) -> String {
    let term = |v: f64| if v < 0.0 { format!("− {:.4}", -v) } else { format!("+ {v:.4}") };
    match model {
        DistanceModel::Linear => format!("d = {:.4}·x {}", c[0], term(c[1])),
        DistanceModel::Polynomial => format!("d = {:.4}·x² {}·x {}", c[0], term(c[1]), term(c[2])),
        DistanceModel::Exponential => format!("d = {:.4}·e^({:.4}·x)", c[0], c[1]),
        DistanceModel::Logarithmic => format!("d = {:.4} {}·ln(x)", c[0], term(c[1])),
        DistanceModel::Power => format!("d = {:.4}·x^({:.4})", c[0], c[1]),
    }
}

/// One fitted model as kept in the calibration file, for reference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitSummary {
    pub model: DistanceModel,
    pub coefficients: Vec<f64>,
    pub r2: f64,
    pub average_error_pct: f64,
}

/// A calibration file (TOML): the chosen model and its coefficients, and every model's fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// The model the `calibrated` method uses (the best fit unless edited).
    pub model: DistanceModel,
    pub coefficients: Vec<f64>,
    #[serde(default)]
    pub samples: usize,
    #[serde(default)]
    pub fits: Vec<FitSummary>,
}

impl Calibration {
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self> {
        let c: Calibration =
            toml::from_str(text).map_err(|e| Error::Config(format!("calibration file {}: {e}", path.display())))?;
        if c.coefficients.len() != c.model.arity() || c.coefficients.iter().any(|v| !v.is_finite()) {
            return Err(Error::Config(format!(
                "calibration file {}: model `{}` takes {} finite coefficients, {} given",
                path.display(),
                c.model.as_str(),
                c.model.arity(),
                c.coefficients.len()
            )));
        }
        Ok(c)
    }

    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.to_owned(), error: source })?;
        Calibration::from_toml_str(&text, path)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# cannot serialise calibration: {e}\n"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples_from(model: DistanceModel, c: &[f64], noise: f64) -> Vec<Sample> {
        // Deterministic pseudo-noise, relative to the distance, in [−noise, noise].
        let mut state = 12345u64;
        (0..60)
            .map(|i| {
                let x = 0.1 + 0.8 * i as f64 / 59.0;
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let u = ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0;
                let d = model.eval(c, x) * (1.0 + noise * u);
                Sample { relative_depth: x, distance_m: d, class: None, line: i + 2 }
            })
            .collect()
    }

    #[test]
    fn every_model_recovers_its_coefficients_exactly_without_noise() {
        for model in DistanceModel::ALL {
            let truth = model.thesis_coefficients();
            let fit = fit(model, &samples_from(model, truth, 0.0), Path::new("s.csv")).unwrap();
            for (got, want) in fit.coefficients.iter().zip(truth) {
                assert!((got - want).abs() < 1e-6 * want.abs().max(1.0), "{model:?}: {:?} vs {truth:?}", fit.coefficients);
            }
            assert!(fit.r2 > 0.999_999, "{model:?} R² {}", fit.r2);
        }
    }

    #[test]
    fn every_model_recovers_its_coefficients_with_noise() {
        for model in DistanceModel::ALL {
            let truth = model.thesis_coefficients();
            let samples = samples_from(model, truth, 0.05);
            let fit = fit(model, &samples, Path::new("s.csv")).unwrap();
            // The curve, not just the numbers: within 3 % (+5 cm) of the truth across the range.
            for s in &samples {
                let (got, want) = (model.eval(&fit.coefficients, s.relative_depth), model.eval(truth, s.relative_depth));
                assert!((got - want).abs() < 0.03 * want + 0.05, "{model:?} at x={}: {got} vs {want}", s.relative_depth);
            }
            assert!(fit.r2 > 0.9, "{model:?} R² {}", fit.r2);
        }
    }

    #[test]
    fn gauss_newton_beats_the_linearisation_on_the_metres() {
        // With additive noise the log-space fit is not the least-squares fit in metres.
        let model = DistanceModel::Exponential;
        let mut samples = samples_from(model, &[9.68, -2.34], 0.0);
        for (i, s) in samples.iter_mut().enumerate() {
            s.distance_m += if i % 2 == 0 { 0.4 } else { -0.4 } * (i % 5) as f64 / 4.0;
        }
        let xs: Vec<f64> = samples.iter().map(|s| s.relative_depth).collect();
        let ds: Vec<f64> = samples.iter().map(|s| s.distance_m).collect();
        let logs: Vec<f64> = ds.iter().map(|d| d.ln()).collect();
        let lin = least_squares(&xs, &logs, |x| vec![1.0, x]).unwrap();
        let fitted = fit(model, &samples, Path::new("s.csv")).unwrap();
        assert!(sse(model, &fitted.coefficients, &xs, &ds) < sse(model, &[lin[0].exp(), lin[1]], &xs, &ds));
    }

    #[test]
    fn the_table_groups_by_true_distance_and_marks_the_best() {
        let mut samples = Vec::new();
        for (i, d) in [2.0, 3.0, 4.0, 5.0].iter().enumerate() {
            for k in 0..5 {
                let x = 0.9 - 0.2 * i as f64 + 0.01 * k as f64;
                samples.push(Sample { relative_depth: x, distance_m: *d, class: None, line: 2 + i * 5 + k });
            }
        }
        let report = calibrate(&samples, Path::new("s.csv")).unwrap();
        assert_eq!(report.groups, vec!["2 m", "3 m", "4 m", "5 m"]);
        assert_eq!(report.group_sizes, vec![5, 5, 5, 5]);
        let best = report.models[report.best].average_error_pct;
        assert!(report.models.iter().all(|m| m.average_error_pct >= best));
        let table = report.table();
        assert!(table.contains("← best") && table.contains("polynomial"), "{table}");
        let cal = report.calibration();
        let back = Calibration::from_toml_str(&cal.to_toml(), Path::new("c.toml")).unwrap();
        assert_eq!(back, cal);
    }

    #[test]
    fn csv_errors_name_the_line() {
        let p = Path::new("samples.csv");
        let e = parse_samples("relative_depth,metres\n0.5,3\n".as_bytes(), p).unwrap_err().to_string();
        assert!(e.starts_with("samples.csv:1:") && e.contains("distance_m"), "{e}");
        let e = parse_samples("relative_depth,distance_m\n0.5,3\n0.4,three\n".as_bytes(), p).unwrap_err().to_string();
        assert!(e.starts_with("samples.csv:3:") && e.contains("`three`"), "{e}");
        let e = parse_samples("relative_depth,distance_m\n0.5,3\n0.4,0\n".as_bytes(), p).unwrap_err().to_string();
        assert!(e.starts_with("samples.csv:3:") && e.contains("positive"), "{e}");
        let e = parse_samples("relative_depth,distance_m\n0.5,-2\n".as_bytes(), p).unwrap_err().to_string();
        assert!(e.starts_with("samples.csv:2:") && e.contains("positive"), "{e}");
        let e = parse_samples("relative_depth,distance_m\n0.5,3\n0.4\n".as_bytes(), p).unwrap_err().to_string();
        assert!(e.starts_with("samples.csv:3:"), "{e}");
        let two = parse_samples("relative_depth,distance_m,class\n0.5,3,Car\n0.4,4,\n".as_bytes(), p).unwrap();
        assert_eq!(two[0].class.as_deref(), Some("Car"));
        assert_eq!(two[1].class, None);
        let e = fit(DistanceModel::Polynomial, &two, p).unwrap_err().to_string();
        assert!(e.starts_with("samples.csv:3:") && e.contains("needs at least 3"), "{e}");
        let zero = parse_samples("relative_depth,distance_m\n0.5,3\n0,4\n".as_bytes(), p).unwrap();
        let e = fit(DistanceModel::Power, &zero, p).unwrap_err().to_string();
        assert!(e.starts_with("samples.csv:3:") && e.contains("logarithm"), "{e}");
    }
}
