//! Helpers the darf-cli tests share: the shared assets and running the binary.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// `../shared` beside the repository (or `DARF_SHARED`).
pub fn shared() -> PathBuf {
    std::env::var_os("DARF_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared"))
}

/// Runs darf-cli with the shared models and `args`.
pub fn darf(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_darf-cli"))
        .arg("--models")
        .arg(shared().join("models"))
        .args(args)
        .output()
        .expect("darf-cli runs")
}

/// A subcommand (`calibrate`, `eval kitti`, `bench`) with the shared models.
pub fn darf_sub(command: &[&str], args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_darf-cli"))
        .args(command)
        .arg("--models")
        .arg(shared().join("models"))
        .args(args)
        .output()
        .expect("darf-cli runs")
}

pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The lines of a JSONL file, each of which must be complete JSON.
pub fn jsonl(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not a complete JSON line: {l}: {e}")))
        .collect()
}
