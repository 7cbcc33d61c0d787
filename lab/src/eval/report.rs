//! report.md (the paper's table layout), report.json and per_image.csv.

use std::fmt::Write as _;
use std::path::Path;

use serde_json::{json, Value};

use super::metrics::{DepthMetrics, EmptyMask, MeanMetrics, BORDER_BAND_PX};
use super::run::{EvalResult, MethodResult};
use super::visual::ERROR_BAR_MAX_M;
use crate::LabError;

fn write(path: &Path, bytes: &[u8]) -> Result<(), LabError> {
    std::fs::write(path, bytes).map_err(|e| LabError::write(path, e))
}

/// Writes the three report files into `out_dir` (which must exist).
pub fn write_all(result: &EvalResult, out_dir: &Path) -> Result<(), LabError> {
    write(&out_dir.join("report.md"), markdown(result).as_bytes())?;
    let json = serde_json::to_vec_pretty(&to_json(result))
        .map_err(|e| LabError::write(out_dir.join("report.json"), e))?;
    write(&out_dir.join("report.json"), &json)?;
    write(&out_dir.join("per_image.csv"), csv(result).as_bytes())
}

fn protocol_line(r: &EvalResult) -> String {
    let p = &r.protocol;
    let resize = p.resize.map_or("native resolution".to_string(), |(w, h)| {
        format!("nearest-neighbour resize to {w}x{h}")
    });
    let range = p
        .gt_range
        .map_or("GT: every finite positive value valid".to_string(), |g| {
            format!("GT valid in [{:.2}, {:.2}] m", g.min_m, g.max_m)
        });
    let empty = match p.empty_mask {
        EmptyMask::Skip => "images with an empty mask are skipped (counted in the tables)",
        EmptyMask::Perfect => {
            "images with an empty mask count as 0 error and 100 % accuracy (TransCG's convention)"
        }
    };
    format!("{resize}; {range}; {empty}")
}

fn table(out: &mut String, methods: &[MethodResult], pick: fn(&MethodResult) -> &MeanMetrics) {
    out.push_str(
        "| method | RMSE (m) | REL | MAE (m) | δ1.05 (%) | δ1.10 (%) | δ1.25 (%) | images | empty mask |\n\
         |---|---|---|---|---|---|---|---|---|\n",
    );
    for m in methods {
        let mean = pick(m);
        let empty = mean.skipped_empty + mean.counted_empty;
        let cells = match mean.mean() {
            Some(d) => format!(
                "{:.3} | {:.3} | {:.3} | {:.2} | {:.2} | {:.2}",
                d.rmse_m, d.rel, d.mae_m, d.delta_pct[0], d.delta_pct[1], d.delta_pct[2]
            ),
            None => "- | - | - | - | - | -".to_string(),
        };
        let _ = writeln!(out, "| {} | {cells} | {} | {empty} |", m.name, mean.images);
    }
}

pub fn markdown(r: &EvalResult) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# didsee eval: {} ({})\n", r.dataset, r.split);
    let _ = writeln!(
        s,
        "- root: `{}`; {} of {} samples",
        r.root.display(),
        r.samples,
        r.samples_available
    );
    let _ = writeln!(s, "- protocol: {}", protocol_line(r));
    let _ = writeln!(
        s,
        "- backends complete in [{:.2}, {:.2}] m (raw depth outside it is missing); a missing \
         prediction counts as 0 m (full error, no δ hit)",
        r.backend_range.min_m, r.backend_range.max_m
    );
    s.push_str(
        "- metrics per image over the mask, then the mean over images; RMSE and MAE in metres\n",
    );
    for n in &r.notes {
        let _ = writeln!(s, "- {n}");
    }
    s.push_str("\n## All valid-GT pixels\n\n");
    table(&mut s, &r.methods, |m| &m.all);
    s.push_str("\n## Object (transparent / specular) pixels\n\n");
    table(&mut s, &r.methods, |m| &m.object);
    let _ = writeln!(
        s,
        "\n## Image borders\n\nMean absolute error of the valid-GT pixels within {BORDER_BAND_PX} px of the \
         image's edges against the others.\n\n| method | MAE border (m) | MAE interior (m) | \
         border / interior |\n|---|---|---|---|"
    );
    for m in &r.methods {
        let (Some(b), Some(i)) = (m.border.mean(), m.interior.mean()) else {
            let _ = writeln!(s, "| {} | - | - | - |", m.name);
            continue;
        };
        let ratio = if i.mae_m > 0.0 {
            format!("{:.2}", b.mae_m / i.mae_m)
        } else {
            "-".into()
        };
        let _ = writeln!(
            s,
            "| {} | {:.4} | {:.4} | {ratio} |",
            m.name, b.mae_m, i.mae_m
        );
    }
    if let Some(names) = &r.class_names {
        let with: Vec<&MethodResult> = r.methods.iter().filter(|m| m.classes.is_some()).collect();
        s.push_str("\n## Class maps\n\n");
        if with.is_empty() {
            s.push_str("No method returned a class map.\n");
        } else {
            let head: String = names.iter().map(|n| format!(" IoU {n} |")).collect();
            let _ = writeln!(s, "| method | pixel accuracy (%) |{head}");
            let _ = writeln!(s, "|---|---|{}", "---|".repeat(names.len()));
            for m in with {
                let Some(c) = &m.classes else { continue };
                let cells: String = c
                    .iou()
                    .iter()
                    .map(|v| v.map_or(" - |".into(), |v| format!(" {v:.3} |")))
                    .collect();
                let acc = c
                    .pixel_accuracy_pct()
                    .map_or("-".into(), |a| format!("{a:.2}"));
                let _ = writeln!(s, "| {} | {acc} |{cells}", m.name);
            }
        }
    }
    s.push_str("\n## Time per frame\n\n| method | mean (ms) |\n|---|---|\n");
    for m in r.methods.iter().skip(1) {
        let _ = writeln!(s, "| {} | {:.1} |", m.name, m.mean_ms);
    }
    if !r.visuals.is_empty() {
        let _ = writeln!(
            s,
            "\n## Side-by-side samples\n\nPanels: RGB | raw input | prediction | GT | absolute \
             error. Depth colour bar (turbo) over [{:.2}, {:.2}] m, error bar over [0, {:.2}] m; \
             black = no depth / invalid GT.\n",
            r.backend_range.min_m, r.backend_range.max_m, ERROR_BAR_MAX_M
        );
        for v in &r.visuals {
            let p = v.display();
            let _ = writeln!(s, "- [{p}]({p})");
        }
    }
    s
}

fn mean_json(m: &MeanMetrics) -> Value {
    json!({
        "mean": m.mean(),
        "images": m.images,
        "skipped_empty_mask": m.skipped_empty,
        "empty_mask_counted_perfect": m.counted_empty,
    })
}

fn to_json(r: &EvalResult) -> Value {
    let methods: Vec<Value> = r
        .methods
        .iter()
        .map(|m| {
            json!({
                "name": m.name,
                "all": mean_json(&m.all),
                "object": mean_json(&m.object),
                "border": mean_json(&m.border),
                "interior": mean_json(&m.interior),
                "classes": m.classes.as_ref().map(|c| json!({
                    "pixel_accuracy_pct": c.pixel_accuracy_pct(),
                    "iou": c.iou(),
                    "confusion_truth_by_predicted": c.counts,
                    "pixels_out_of_range": c.out_of_range,
                })),
                "mean_ms_per_frame": m.mean_ms,
            })
        })
        .collect();
    json!({
        "dataset": r.dataset,
        "split": r.split,
        "root": r.root,
        "samples": r.samples,
        "samples_available": r.samples_available,
        "backend_range_m": [r.backend_range.min_m, r.backend_range.max_m],
        "protocol": {
            "resize": r.protocol.resize,
            "gt_range_m": r.protocol.gt_range.map(|g| [g.min_m, g.max_m]),
            "empty_mask": r.protocol.empty_mask,
        },
        "units": "rmse_m and mae_m in metres, rel unitless, delta_pct in percent (thresholds 1.05, 1.10, 1.25, strict <)",
        "class_names": r.class_names,
        "notes": r.notes,
        "methods": methods,
        "visuals": r.visuals,
    })
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

pub fn csv(r: &EvalResult) -> String {
    let mut s = String::from(
        "index,id,method,mask,pixels,rmse_m,rel,mae_m,delta_1.05_pct,delta_1.10_pct,delta_1.25_pct,ms\n",
    );
    for row in &r.rows {
        let m = row.metrics.map_or(",,,,,".to_string(), |d: DepthMetrics| {
            format!(
                "{:.6},{:.6},{:.6},{:.4},{:.4},{:.4}",
                d.rmse_m, d.rel, d.mae_m, d.delta_pct[0], d.delta_pct[1], d.delta_pct[2]
            )
        });
        let _ = writeln!(
            s,
            "{},{},{},{},{},{m},{:.3}",
            row.index,
            csv_field(&row.id),
            csv_field(&row.method),
            row.mask,
            row.pixels,
            row.ms
        );
    }
    s
}
