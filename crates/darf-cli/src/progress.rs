//! A progress bar over a known number of frames (hidden when standard error is not a terminal).

use indicatif::{ProgressBar, ProgressStyle};

/// A bar for `len` frames, or a hidden one when `quiet`.
pub fn frames(len: u64, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template("[{elapsed_precise}] {wide_bar} {pos}/{len} {msg}") {
        bar.set_style(style);
    }
    bar
}
