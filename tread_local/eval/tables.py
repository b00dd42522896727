"""What `tread eval` and the HTML report show of an eval record (evaluate.py): method labels, numbers, the
summary lines."""

from __future__ import annotations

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
