#!/usr/bin/env python3
"""Writes FIDELITY.md's summary from its own generated sections, so the summary cannot say
what the tables do not.

    python policies/tools/fidelity_summary.py [policies/FIDELITY.md] [--check]

Every `<!-- fidelity:NAME -->` section that `exbody fidelity --write` made ends with a
"Twin vs MuJoCo (...): **pass|fail**" line and one line per scenario; this script collects
them into the table between `<!-- summary -->` and `<!-- /summary -->` (one row per section:
the scenarios, survival in each simulator, the error ratios or the absolute comparisons, the
verdict, and the reason of each failure). Sweep sections (no verdict) are left out.
`--check` exits 1 when the file's summary differs from the one the sections give.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

SECTION = re.compile(r"<!-- fidelity:(?P<name>[^>]+?) -->\n(?P<body>.*?)<!-- /fidelity:(?P=name) -->", re.S)
ROW = re.compile(r"^\| (?P<scenario>[^|]*?) \| (?P<sim>rapier|MuJoCo) \| (?P<survived>[\d.]+)(?P<fell> \(fell\))? \|", re.M)
VERDICT = re.compile(r"^Twin vs MuJoCo \(.*\): \*\*(?P<v>pass|fail)\*\*$", re.M)
SCENARIO = re.compile(r"^- (?P<name>[a-z_]+): (?P<word>pass|FAIL): (?P<why>.*)$", re.M)
START, END = "<!-- summary -->", "<!-- /summary -->"


def summary(text: str) -> str:
    rows = ["| section | scenarios | survived, twin / MuJoCo | twin vs MuJoCo error | verdict |", "|---|---|---|---|---|"]
    for m in SECTION.finditer(text):
        body = m.group("body")
        verdict = VERDICT.search(body)
        if not verdict:
            continue
        runs = ROW.findall(body)
        twin = [r for r in runs if r[1] == "rapier"]
        mj = [r for r in runs if r[1] == "MuJoCo"]
        survived = f"{sum(not r[3] for r in twin)}/{len(twin)} / {sum(not r[3] for r in mj)}/{len(mj)}"
        # The side-by-side comparison after the verdict's reason is not part of the summary.
        scen = [(n, w, why.split("; the two runs side by side")[0]) for n, w, why in SCENARIO.findall(body)]
        errs = []
        for name, word, why in scen:
            ratio = re.search(r"= ([\d.]+)", why)
            if ratio:
                errs.append(ratio.group(1) + ("" if word == "pass" else " (fail)"))
            elif "compared absolutely" in why:
                errs.append("≈0 (abs)" if word == "pass" else "abs (fail)")
            else:
                errs.append(why.split(":")[0] if word == "pass" else "fail")
        fails = [f"{name}: {why}" for name, word, why in scen if word == "FAIL"]
        v = verdict.group("v")
        cell = "**pass**" if v == "pass" else "**fail**: " + "; ".join(fails)
        rows.append(f"| `{m.group('name')}` | {', '.join(n for n, _, _ in scen)} | {survived} | {', '.join(errs)} | {cell} |")
    return "\n".join(rows) + "\n"


def rewrite(text: str) -> str:
    if START not in text or END not in text:
        raise SystemExit(f"no {START} ... {END} block to fill")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{summary(text)}{END}{tail}"


def main(argv: list[str]) -> int:
    args = [a for a in argv if a != "--check"]
    path = Path(args[0]) if args else Path(__file__).resolve().parents[1] / "FIDELITY.md"
    text = path.read_text()
    new = rewrite(text)
    if "--check" in argv:
        if new != text:
            print(f"{path}: the summary does not match its sections (run {Path(__file__).name})")
            return 1
        return 0
    path.write_text(new)
    print(f"wrote the summary of {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
