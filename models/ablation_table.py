"""The ablation table from the evaluations `models/ablation.sh` wrote.

    python3 models/ablation_table.py WORK [--readme models/README.md]

Prints a markdown table: per row, the mean over seeds and the spread (max - min) of RMSE,
REL, MAE and delta1.05 on object (transparent and specular) pixels and on all pixels, beside
the paper's TransCG rows. With --readme, the table also replaces the block between
`<!-- ablation:begin -->` and `<!-- ablation:end -->` in that file.
"""

import json
import sys
from pathlib import Path

ROWS = [
    ("1-diffusion", "baseline: standard diffusion training, trailing timesteps", "0.017 / 0.026 / 0.012 / 88.65"),
    ("2-zero-snr", "+ zero terminal-SNR schedule", "0.014 / 0.020 / 0.009 / 91.60"),
    ("3-single-step", "+ single-step training (x0 = -v at t = T, pixel-space L1)", "0.013 / 0.017 / 0.008 / 91.96"),
    ("4-didsee", "+ semantic enhancer: DidSee", "0.011 / 0.014 / 0.006 / 94.19"),
]
METHOD = "didsee:model"


def metrics(report: Path, region: str):
    r = json.loads(report.read_text())
    m = next(m for m in r["methods"] if m["name"] == METHOD)[region]["mean"]
    return [m["rmse_m"], m["rel"], m["mae_m"], m["delta_pct"][0]], r["samples"]


def cell(values, fmt):
    mean = sum(values) / len(values)
    spread = max(values) - min(values)
    return f"{mean:{fmt}} ± {spread:{fmt}}" if len(values) > 1 else f"{mean:{fmt}}"


def table(work: Path) -> str:
    lines = []
    samples = None
    for region, title in (("object", "object pixels"), ("all", "all pixels")):
        lines += [
            f"**{title}** (mean ± spread over seeds; RMSE and MAE in metres, δ1.05 in %):",
            "",
            "| row | seeds | RMSE | REL | MAE | δ1.05 | paper (TransCG): RMSE / REL / MAE / δ1.05 |",
            "|---|---|---|---|---|---|---|",
        ]
        for key, label, paper in ROWS:
            runs = sorted(work.glob(f"{key}-seed*/eval/report.json"))
            if not runs:
                lines.append(f"| {label} | 0 | - | - | - | - | {paper} |")
                continue
            got = [metrics(p, region) for p in runs]
            samples = got[0][1]
            cols = list(zip(*[g[0] for g in got]))
            lines.append(
                f"| {label} | {len(runs)} | {cell(cols[0], '.4f')} | {cell(cols[1], '.3f')} | "
                f"{cell(cols[2], '.4f')} | {cell(cols[3], '.2f')} | {paper} |"
            )
        lines.append("")
    lines.append(f"Held-out synthetic seed 2, {samples} frames, `{METHOD}` (the network's own depth).")
    return "\n".join(lines) + "\n"


def main(argv):
    if not argv or argv[0].startswith("-"):
        sys.exit(__doc__)
    text = table(Path(argv[0]))
    print(text, end="")
    if len(argv) == 3 and argv[1] == "--readme":
        readme = Path(argv[2])
        s = readme.read_text()
        begin, end = "<!-- ablation:begin -->", "<!-- ablation:end -->"
        if begin not in s or end not in s:
            sys.exit(f"{readme}: no {begin} ... {end} block to replace")
        head, rest = s.split(begin, 1)
        _, tail = rest.split(end, 1)
        readme.write_text(f"{head}{begin}\n{text}{end}{tail}")


if __name__ == "__main__":
    main(sys.argv[1:])
