"""The rich tables `tread eval` prints from an eval record (evaluate.py)."""

from __future__ import annotations

from rich.table import Table

from tread_local.eval.metrics import TOLERANCES_S

LABELS = {  # "n=VLM": as many parts as the VLM's segments; "n=true": as the ground truth's; "own n": its own
    "vlm": "VLM",
    "vlm_refined": "VLM+refine",
    "uniform@pred": "uniform n=VLM",
    "uniform@true": "uniform n=true",
    "kinematic@pred": "kinem. n=VLM",
    "kinematic@true": "kinem. n=true",
    "kinematic@own": "kinem. own n",
}


def num(x: float | None, fmt: str = ".2f") -> str:
    return "-" if x is None else format(x, fmt)


def segmentation_table(record: dict) -> Table:
    ep = record["episodes"]
    title = f"segmentation vs {record['ground_truth']} ({ep['evaluated']} episodes)"
    taus = [f"{t:g}" for t in TOLERANCES_S]
    table = Table(
        "method",
        "parts",
        "err fr",
        "err s",
        *(f"F1@{t}" for t in taus),
        "IoU",
        title=title,
        caption="err: boundary error (frames, seconds), ordered matching; F1 at tolerance (s); IoU: ordered segment "
        "matching",
    )
    for name, m in record["methods"].items():
        table.add_row(
            LABELS.get(name, name),
            num(m["mean_parts"], ".1f"),
            num(m["boundary_error_frames"]),
            num(m["boundary_error_s"], ".3f"),
            *(num(m["f1"][t], ".3f") for t in taus),
            num(m["iou"], ".3f"),
        )
    return table


def summary_lines(record: dict) -> list[str]:
    r, plan = record["refinement"], record["plan"]
    err = r["boundary_error_frames"]
    lines = [
        (
            f"kinematic refinement (window {r['window_s']:g} s): moved {r['moved']} of {r['boundaries']} VLM "
            f"boundaries; boundary error {num(err['unrefined'])} -> {num(err['refined'])} frames (change "
            f"{num(err['change'], '+.2f')})"
            + (
                f"; labels already hold {r['labels_already_refined']} kinematic_snap repairs"
                if r["labels_already_refined"]
                else ""
            )
        ),
        "refinement made worse (of the boundaries paired with a true one): "
        + ", ".join(
            f"{LABELS.get(m, m)} {e['worse']}/{e['paired']}" + (f" ({e['worse_share']:.1%})" if e["paired"] else "")
            for m, e in r["per_method"].items()
        ),
        (
            f"stage-1 plan count accuracy {num(plan['count_accuracy'], '.3f')} over {plan['episodes']} episodes "
            f"(mean |plan - true| {num(plan['mean_abs_count_error'])} sub-tasks)"
        ),
    ]
    ep = record["episodes"]
    if ep["done_without_truth"] or ep["truth_not_done"]:
        lines.append(
            f"not evaluated: done but no ground truth {ep['done_without_truth']}; ground truth but not done "
            f"{ep['truth_not_done']}"
        )
    return lines


def repairs_table(record: dict) -> Table:
    table = Table(
        "stage", "answers", "repaired", "asked again", "share needing either", title="answers that needed repair"
    )
    for stage, c in record["repairs"].items():
        table.add_row(stage, str(c["answers"]), str(c["repaired"]), str(c["retried"]), num(c["share"], ".3f"))
    return table


def paraphrase_table(record: dict) -> Table | None:
    p = record["paraphrases"]
    if p is None:
        return None
    table = Table(
        show_header=False,
        title=f"paraphrases (all-MiniLM-L6-v2; {p['paraphrases']} paraphrases of {p['segments']} segments)",
    )
    rows = [
        ("fidelity: cosine to the label (mean)", num(p["fidelity"], ".3f")),
        ("diversity: pairwise cosine (mean, lower = more varied)", num(p["diversity"], ".3f")),
        ("distinct-1 / distinct-2", f"{num(p['distinct_1'], '.3f')} / {num(p['distinct_2'], '.3f')}"),
        (
            f"near-duplicate pairs (cosine >= {record['settings']['near_duplicate_cosine']:g})",
            f"{p['near_duplicate_pairs']} ({num(p['near_duplicate_share'], '.1%')})",
        ),
        ("lost the action", num(p["lost_action_share"], ".1%")),
        ("lost the object", num(p["lost_object_share"], ".1%")),
    ]
    for k, v in rows:
        table.add_row(k, v)
    return table
