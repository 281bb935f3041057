//! The thesis's distance models: relative depth to metres (SPEC §2.5).

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The thesis's five regressions from relative depth `x` to metres.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DistanceModel {
    /// `d = a·x + b`
    Linear,
    /// `d = a·x² + b·x + c`
    Polynomial,
    /// `d = a·e^(b·x)`
    Exponential,
    /// `d = a + b·ln(x)`
    Logarithmic,
    /// `d = a·x^b`
    Power,
}

impl DistanceModel {
    pub const ALL: [DistanceModel; 5] = [
        DistanceModel::Linear,
        DistanceModel::Polynomial,
        DistanceModel::Exponential,
        DistanceModel::Logarithmic,
        DistanceModel::Power,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            DistanceModel::Linear => "linear",
            DistanceModel::Polynomial => "polynomial",
            DistanceModel::Exponential => "exponential",
            DistanceModel::Logarithmic => "logarithmic",
            DistanceModel::Power => "power",
        }
    }

    /// The thesis's coefficients (§7.2.3), fitted on its own camera at 2–5 m.
    pub fn thesis_coefficients(&self) -> &'static [f64] {
        match self {
            DistanceModel::Linear => &[-7.18, 6.77],
            DistanceModel::Polynomial => &[11.68, -18.80, 9.43],
            DistanceModel::Exponential => &[9.68, -2.34],
            DistanceModel::Logarithmic => &[0.66, -3.43],
            DistanceModel::Power => &[1.46, -1.01],
        }
    }

    /// Number of coefficients the model takes.
    pub fn arity(&self) -> usize {
        self.thesis_coefficients().len()
    }

    /// Metres at relative depth `x` with coefficients `c`.
    pub fn eval(&self, c: &[f64], x: f64) -> f64 {
        match self {
            DistanceModel::Linear => c[0] * x + c[1],
            DistanceModel::Polynomial => c[0] * x * x + c[1] * x + c[2],
            DistanceModel::Exponential => c[0] * (c[1] * x).exp(),
            DistanceModel::Logarithmic => c[0] + c[1] * x.ln(),
            DistanceModel::Power => c[0] * x.powf(c[1]),
        }
    }
}

impl FromStr for DistanceModel {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        DistanceModel::ALL.into_iter().find(|m| m.as_str() == s).ok_or_else(|| {
            Error::Config(format!("unknown distance model `{s}` (known: linear, polynomial, exponential, logarithmic, power)"))
        })
    }
}
