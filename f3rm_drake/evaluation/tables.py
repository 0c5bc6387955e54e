"""Result tables laid out like the paper's Tables 1 and 2, with its numbers beside ours.

Each of our counts reads "k/n [lo-hi %]": k successes of n trials and the Wilson 95 % interval of the
success rate in whole percent (``count_cell``); the paper's counts are bare "k/n". The CSV holds the same
text as the Markdown."""

from __future__ import annotations

import csv
import io

from f3rm_drake.evaluation.protocols import LANGUAGE_CATEGORIES
from f3rm_drake.evaluation.statistics import wilson_interval
from f3rm_drake.scenes import TASK_FAMILIES

TASK_TITLES = {"mug_lip": "Mug lip", "mug_handle": "Mug handle", "caterpillar_ear": "Caterpillar ear",
               "screwdriver_handle": "Screwdriver handle", "cup_on_rack": "Cup on rack"}
#: Paper Table 1 (successes out of 10 per task), by paper row.
PAPER_FEWSHOT = {
    "MIRA": (1, 2, 6, 3, 3), "Density": (5, 5, 10, 2, 5), "Intermediate": (2, 2, 1, 3, 1),
    "RGB": (4, 3, 9, 1, 4), "DINO ViT": (5, 4, 8, 6, 8), "CLIP ViT": (7, 7, 8, 6, 6),
    "CLIP ResNet": (9, 6, 9, 8, 7),
}
#: Paper Table 2 (successes out of 10 per category).
PAPER_LANGUAGE = {"color": 7, "material": 7, "relational": 4, "general": 4, "ood": 9}
PAPER_LANGUAGE_TITLE = "Paper (CLIP ViT-L/14)"
CATEGORY_TITLES = {"color": "Color", "material": "Material", "relational": "Relational", "general": "General",
                   "ood": "OOD"}


def paper_row(teacher: str) -> str | None:
    """The paper's row for one of our teachers (None: no counterpart, e.g. sim-oracle)."""
    if teacher in ("density", "rgb", "intermediate"):
        return {"density": "Density", "rgb": "RGB", "intermediate": "Intermediate"}[teacher]
    if teacher.startswith("dino"):
        return "DINO ViT"
    if teacher.startswith("clip-vit"):
        return "CLIP ViT"
    if teacher.startswith("clip-rn"):
        return "CLIP ResNet"
    return None


def teacher_title(teacher: str) -> str:
    return f"{teacher} (privileged)" if teacher == "sim-oracle" else teacher


def count_cell(successes: int, trials: int) -> str:
    """"k/n [lo-hi %]" with the Wilson 95 % interval in whole percent; "-" without trials."""
    if not trials:
        return "-"
    low, high = wilson_interval(successes, trials)
    return f"{successes}/{trials} [{round(100 * low)}-{round(100 * high)} %]"


def _count(records: list[dict], **match) -> tuple[int, int]:
    sel = [r for r in records if all(r.get(k) == v for k, v in match.items())]
    return sum(bool(r["success"]) for r in sel), len(sel)


def fewshot_rows(records: list[dict], skipped: dict[str, str] | None = None) -> list[dict]:
    """One row per teacher: per-task and total counts (``count_cell``), with the paper's counts."""
    rows = []
    for teacher in sorted({r["teacher"] for r in records} | set(skipped or {})):
        row = {"Teacher": teacher_title(teacher)}
        paper = PAPER_FEWSHOT.get(paper_row(teacher) or "")
        tot_k = tot_n = 0
        for i, task in enumerate(TASK_FAMILIES):
            k, n = _count(records, teacher=teacher, task=task)
            tot_k, tot_n = tot_k + k, tot_n + n
            row[TASK_TITLES[task]] = count_cell(k, n)
            row[f"{TASK_TITLES[task]} (paper)"] = f"{paper[i]}/10" if paper else "-"
        row["Total"] = count_cell(tot_k, tot_n)
        row["Total (paper)"] = f"{sum(paper)}/50" if paper else "-"
        row["Note"] = (skipped or {}).get(teacher, "")
        rows.append(row)
    rows.append({"Teacher": "MIRA (paper only)", **{f"{TASK_TITLES[t]} (paper)": f"{v}/10" for t, v in
                                                    zip(TASK_FAMILIES, PAPER_FEWSHOT["MIRA"])},
                 "Total (paper)": "15/50"})
    return rows


def language_rows(records: list[dict]) -> list[dict]:
    """Paper Table 2: one row per query category and the total; one column of
    counts (``count_cell``) per teacher, the paper's count (CLIP ViT-L/14) beside them."""
    teachers = sorted({r["teacher"] for r in records})
    rows = []
    for cat in (*LANGUAGE_CATEGORIES, None):
        row = {"Category": CATEGORY_TITLES[cat] if cat else "Total"}
        for teacher in teachers:
            k, n = _count(records, teacher=teacher, **({"category": cat} if cat else {}))
            row[teacher_title(teacher)] = count_cell(k, n)
        row[PAPER_LANGUAGE_TITLE] = f"{PAPER_LANGUAGE[cat]}/10" if cat else f"{sum(PAPER_LANGUAGE.values())}/50"
        rows.append(row)
    return rows


def to_markdown(rows: list[dict], title: str) -> str:
    cols = list(dict.fromkeys(k for r in rows for k in r))
    lines = [f"## {title}", "", "| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(str(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def to_csv(rows: list[dict]) -> str:
    cols = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def failure_breakdown(records: list[dict]) -> list[dict]:
    """Counts of each failure reason per teacher."""
    out = {}
    for r in records:
        out.setdefault(r["teacher"], {}).setdefault(r["reason"], 0)
        out[r["teacher"]][r["reason"]] += 1
    return [{"Teacher": teacher_title(t), **reasons} for t, reasons in sorted(out.items())]
