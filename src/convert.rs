//! `ftact convert --model IN --out OUT --weights f16|q8_0`: the CLI face of
//! `ftact_offline::convert::convert` (format rules and layout: quant/README.md). Adds a progress
//! bar on stderr when stderr is a terminal; prints nothing else itself.

use std::io::IsTerminal;
use std::path::Path;

use ftact_offline::convert::{self, Target};

/// Converts `model` into the new directory `out`; returns the summary to print.
pub fn convert(model: &Path, out: &Path, weights: &str) -> Result<String, String> {
    let t = Target::parse(weights).ok_or_else(|| format!("--weights: expected f16 or q8_0, found `{weights}`"))?;
    let tty = std::io::stderr().is_terminal();
    let mut last = usize::MAX;
    let r = convert::convert(model, out, t, |done, total| {
        // only on a terminal, and only when the shown percentage changes
        let pct = done * 100 / total.max(1);
        if tty && pct != last {
            last = pct;
            let bar = "#".repeat(pct / 4) + &" ".repeat(25 - pct / 4);
            eprint!("\rconvert {}: [{bar}] {pct:3}% of {:.2} GB", t.name(), total as f64 / 1e9);
        }
    });
    if tty && last != usize::MAX {
        eprintln!();
    }
    r.map(|s| s + "\n").map_err(|e| e.to_string())
}
