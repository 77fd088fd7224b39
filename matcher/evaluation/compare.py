"""Compare evaluation reports: one table (and bar chart) of Acc15 over methods and variants.

    python -m matcher.compare eval_local/metrics.json eval_global/metrics.json \\
        [--out comparison.md] [--append-to eval_local/report.md]

Rows are (method, variant) of every report, columns its query sets; this is the paper's central
comparison when the reports are local features (with / without M and O) and the global
baseline on the same unseen-object test set. Writes ``comparison.md`` (next to the first report
unless ``--out``) and ``figures/comparison.png`` beside it; ``--append-to`` adds the table and
the figure to a report.md. An existing ``--out`` (or chart) is replaced only with
``--overwrite``; exit 2 for a bad report or output, the message names the file (the command
line: ``matcher.evaluation.cli``).
"""

from __future__ import annotations

import json
from pathlib import Path

from matcher import guard
from template_bank.inputs import refuse_input_out


def load(paths) -> list[dict]:
    out = []
    for p in paths:
        try:
            out.append(json.loads(Path(p).read_text()))
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"cannot read report {p}: {err}") from err
        if "sets" not in out[-1]:
            raise ValueError(f"{p} is not a matcher.eval metrics.json (no 'sets')")
    return out


def table(reports: list[dict]) -> tuple[str, dict]:
    sets = list(dict.fromkeys(s for r in reports for s in r["sets"]))
    lines = ["| method | variant | " + " | ".join(f"{s} Acc15 (%)" for s in sets)
             + f" | {sets[0]} recognition (%) | {sets[0]} mean pose error (deg) |",
             "|---|---|" + "---|" * (len(sets) + 2)]
    bars = {}
    for r in reports:
        first = next(iter(r["sets"].values()))
        for v in first["variants"]:
            cells = []
            for s in sets:
                x = r["sets"].get(s, {}).get("variants", {}).get(v)
                cells.append("-" if x is None else f"{100 * x['acc15']:.1f}")
            m = first["variants"][v]
            lines.append(f"| {r['method']} | {v} | " + " | ".join(cells)
                         + f" | {100 * m['recognition']['overall']:.1f} | "
                           f"{m['mean_pose_error_deg']:.1f} |")
            bars[f"{r['method']}: {v}"] = 100 * m["acc15"]
    return "\n".join(lines) + "\n", bars


def check_outputs(args, out: Path, fig: Path) -> None:
    """Before anything is written: an existing file is replaced only with --overwrite (a
    mistyped --out once turned a bank into markdown), and never an input."""
    refuse_input_out(out, [(f"report {p}", p) for p in args.reports]
                     + [("--append-to", args.append_to)], ValueError)
    for path, what in ((out, "--out"), (fig, "the chart")):
        if path.is_dir():
            raise ValueError(f"{what} {path}: is a folder")
        if path.exists() and not args.overwrite:
            raise ValueError(f"{what} {path}: exists; pass --overwrite to replace it")


def compare(args) -> str:
    """Write the comparison of ``args.reports`` (the parsed ``matcher.compare`` arguments);
    returns the table. Bad reports and outputs raise ``ValueError`` before anything is
    written."""
    from matcher.evaluation.figures import bar_chart

    out = Path(args.out) if args.out else Path(args.reports[0]).with_name("comparison.md")
    fig = out.parent / "figures" / "comparison.png"
    reports = load(args.reports)
    check_outputs(args, out, fig)
    text, bars = table(reports)
    bar_chart(bars, fig, title="Acc15 on the test set: local vs global, ablations")
    md = ("## Local vs global features, with and without M and O\n\n" + text + "\n"
          f"![comparison]({fig.relative_to(out.parent)})\n")
    if args.append_to:
        with open(args.append_to, "a") as f:
            f.write("\n" + md)
    out.write_text(md)
    guard.add_to_report(out.parent, [out, fig])  # derived files: eval --overwrite may replace
    return text
