//! Chooses a training run's checkpoint by its validation reports, with the rule of
//! `models/README.md`: the lowest object RMSE among the checkpoints whose all-pixel RMSE is
//! no worse than the baseline's (the model the run started from). Object RMSE alone would
//! pick checkpoints that buy the objects with a worse background (the checkpoints of the
//! last stage alternate between the two).
//!
//!     cargo run --release -p didsee-service --example choose_checkpoint -- BASELINE RUN...
//!
//! Each argument is a `didsee eval --backend didsee --out DIR` folder. The chosen folder's
//! name goes to stdout (`models/retrain.sh` reads it), a table of all to stderr.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

/// The validation numbers of one model, in metres.
#[derive(Debug, Clone, PartialEq)]
struct Scores {
    object_rmse_m: f64,
    all_rmse_m: f64,
}

/// The index of the chosen candidate: the lowest object RMSE among those whose all-pixel RMSE
/// is at most `max_all_rmse_m`; `None` when none qualifies.
fn choose(candidates: &[Scores], max_all_rmse_m: f64) -> Option<usize> {
    candidates
        .iter()
        .enumerate()
        .filter(|(_, s)| s.all_rmse_m <= max_all_rmse_m)
        .min_by(|(_, a), (_, b)| a.object_rmse_m.total_cmp(&b.object_rmse_m))
        .map(|(i, _)| i)
}

/// The `didsee` row of an eval folder's report.json.
fn read_scores(dir: &Path) -> Result<Scores> {
    let path = dir.join("report.json");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let report: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let methods = report["methods"]
        .as_array()
        .map(Vec::as_slice)
        .unwrap_or(&[]);
    let Some(m) = methods.iter().find(|m| m["name"] == "didsee") else {
        bail!(
            "{}: no `didsee` method (evaluate with --backend didsee)",
            path.display()
        );
    };
    let metric = |mask: &str| {
        m[mask]["mean"]["rmse_m"]
            .as_f64()
            .with_context(|| format!("{}: no {mask}.mean.rmse_m", path.display()))
    };
    Ok(Scores {
        object_rmse_m: metric("object")?,
        all_rmse_m: metric("all")?,
    })
}

fn main() -> Result<()> {
    let dirs: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let Some((baseline, runs)) = dirs.split_first().filter(|(_, r)| !r.is_empty()) else {
        bail!("usage: choose_checkpoint BASELINE_EVAL_DIR CHECKPOINT_EVAL_DIR...");
    };
    let base = read_scores(baseline)?;
    let scores: Vec<Scores> = runs.iter().map(|d| read_scores(d)).collect::<Result<_>>()?;
    eprintln!("| eval | object RMSE (m) | all-pixel RMSE (m) |");
    eprintln!("|---|---|---|");
    eprintln!(
        "| {} (baseline) | {:.4} | {:.4} |",
        baseline.display(),
        base.object_rmse_m,
        base.all_rmse_m
    );
    for (d, s) in runs.iter().zip(&scores) {
        eprintln!(
            "| {} | {:.4} | {:.4} |",
            d.display(),
            s.object_rmse_m,
            s.all_rmse_m
        );
    }
    let Some(i) = choose(&scores, base.all_rmse_m) else {
        bail!(
            "no checkpoint has an all-pixel RMSE at most the baseline's {:.4} m",
            base.all_rmse_m
        );
    };
    let name = runs[i]
        .file_name()
        .and_then(|n| n.to_str())
        .with_context(|| format!("{}: no folder name", runs[i].display()))?;
    eprintln!("chosen: {name}");
    println!("{name}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(object_rmse_m: f64, all_rmse_m: f64) -> Scores {
        Scores {
            object_rmse_m,
            all_rmse_m,
        }
    }

    #[test]
    fn lowest_object_rmse_among_those_no_worse_on_all_pixels() {
        // Steps 450, 300 and 600 of the embedded model's last stage (models/README.md): 450
        // has the lowest object error but a worse background than the start (0.0581 m).
        let c = [s(0.0436, 0.0625), s(0.0503, 0.0548), s(0.0477, 0.0559)];
        assert_eq!(choose(&c, 0.0581), Some(2));
        assert_eq!(choose(&c, 0.07), Some(0));
        assert_eq!(choose(&c, 0.0559), Some(2));
        assert_eq!(choose(&c, 0.05), None);
        assert_eq!(choose(&[], 1.0), None);
    }
}
