"""A run's labels against ground truth, beside the baselines, per episode and overall: the
eval.json record that `tread eval` prints and writes.

Episodes evaluated: those done in labels.jsonl that the ground truth has. Methods (segmentations
of each such episode), all scored with eval/metrics.py:
- vlm: the labels' segments as stored (after stage-2 repair, and refinement if the run had it);
- vlm_refined: those with kinematic refinement applied now (window refine.window_s);
- uniform@pred / kinematic@pred: as many parts as the VLM's segments;
- uniform@true / kinematic@true: as many parts as the ground truth (an oracle count);
- kinematic@own: as many parts as the kinematic segmenter's penalised change-point detection finds.
Refinement's effect is measured on every method but vlm_refined: each segmentation refined, and each of its
boundaries paired with a true one (ordered matching) counted as moved closer or farther (refinement.per_method).
Overall numbers pool the episodes: boundary error is the mean over every paired boundary (each
boundary weighs the same), F1 is computed from the summed matches (micro), IoU is the mean of the
episodes' mean IoU. Plan count accuracy compares the stage-1 plan (after merging repeats) with the
true number of segments. Repair shares count every answer in labels.jsonl, and paraphrase metrics every
done episode's paraphrases, ground truth or not.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from tread_local.eval import baselines
from tread_local.eval.ground_truth import Truth
from tread_local.eval.metrics import (
    TOLERANCES_S,
    BoundaryMatch,
    RefineEffect,
    boundary_error,
    boundary_match,
    mean_iou,
    refinement_effect,
)
from tread_local.eval.paraphrase import NEAR_DUPLICATE_COSINE, Encoder, score_segment
from tread_local.kinematics import (  # REFINE_RULE: a refinement, not a repair of a bad answer (not in repair shares)
    LIBERO_LAYOUT,
    REFINE_RULE,
    StateLayout,
    events,
    signals,
)
from tread_local.labels import STAGES, EpisodeLabels
from tread_local.repair import min_frames as min_frames_of

METHODS = (
    "vlm",
    "vlm_refined",
    "uniform@pred",
    "uniform@true",
    "kinematic@pred",
    "kinematic@true",
    "kinematic@own",
)
REFINED = tuple(m for m in METHODS if m != "vlm_refined")  # the methods refinement's effect is measured on


@dataclass(frozen=True)
class EpisodeMethods:
    ranges: dict[str, list[tuple[int, int]]]  # method -> its segmentation
    moved: int  # VLM boundaries refinement moved
    effects: dict[str, RefineEffect]  # method in REFINED -> what refining it did


def episode_methods(
    arrays: dict[str, np.ndarray],
    vlm: list[tuple[int, int]],
    truth: list[tuple[int, int]],
    *,
    fps: float,
    layout: StateLayout,
    where: str,
    window_s: float,
    min_frames: int,
) -> EpisodeMethods:
    """Every method's segmentation of one episode (`vlm`: the labels' segments) and refinement's effect on each."""
    length = truth[-1][1]
    sig = signals(arrays, fps, layout, where)  # once: the refinement and the kinematic baselines read them
    found = events(sig, length)

    def refine(ranges: list[tuple[int, int]]) -> tuple[list[tuple[int, int]], int]:
        return baselines.refined(ranges, found, fps=fps, length=length, window_s=window_s, min_frames=min_frames)

    kin = {"length": length, "min_frames": min_frames}
    ranges = {
        "vlm": vlm,
        "vlm_refined": refine(vlm)[0],
        "uniform@pred": baselines.uniform(length, len(vlm)),
        "uniform@true": baselines.uniform(length, len(truth)),
        "kinematic@pred": baselines.kinematic(sig, parts=len(vlm), **kin),
        "kinematic@true": baselines.kinematic(sig, parts=len(truth), **kin),
        "kinematic@own": baselines.kinematic(sig, parts=None, **kin),
    }
    effects = {m: refinement_effect(ranges[m], refine(ranges[m])[0], truth) for m in REFINED}
    return EpisodeMethods(ranges, refine(vlm)[1], effects)


def score_ranges(pred: list[tuple[int, int]], truth: list[tuple[int, int]], fps: float) -> dict:
    err = boundary_error(pred, truth, fps)
    matches = {f"{tau:g}": boundary_match(pred, truth, fps, tau) for tau in TOLERANCES_S}
    return {
        "parts": len(pred),
        "boundary_pairs": err.pairs,
        "boundary_error_frames": err.frames,
        "boundary_error_s": err.seconds,
        "f1": {tau: m.f1 for tau, m in matches.items()},
        "matches": {tau: asdict(m) for tau, m in matches.items()},
        "iou": mean_iou(pred, truth),
        "ranges": [list(r) for r in pred],
    }


def pool_scores(per_episode: list[dict]) -> dict:
    """score_ranges records of many episodes pooled (the module's docstring says how)."""
    pairs = sum(e["boundary_pairs"] for e in per_episode)
    frames = sum(e["boundary_error_frames"] * e["boundary_pairs"] for e in per_episode if e["boundary_pairs"])
    seconds = sum(e["boundary_error_s"] * e["boundary_pairs"] for e in per_episode if e["boundary_pairs"])
    f1 = {}
    for tau in (f"{t:g}" for t in TOLERANCES_S):
        total = sum((BoundaryMatch(**e["matches"][tau]) for e in per_episode), BoundaryMatch(0, 0, 0))
        f1[tau] = total.f1 if per_episode else None  # nothing scored: no F1 (an empty match would say 1.0)
    return {
        "episodes": len(per_episode),
        "mean_parts": float(np.mean([e["parts"] for e in per_episode])) if per_episode else None,
        "boundary_pairs": pairs,
        "boundary_error_frames": frames / pairs if pairs else None,
        "boundary_error_s": seconds / pairs if pairs else None,
        "f1": f1,
        "iou": float(np.mean([e["iou"] for e in per_episode])) if per_episode else None,
    }


def repair_counts(records: Sequence[EpisodeLabels]) -> dict[str, dict]:
    """Per stage: answers kept (decompose, segment: one per episode; diversify: one per segment),
    how many had a repair recorded, how many came from an episode asked again (its first answer
    rejected), and the share needing either."""
    out = {}
    for stage in STAGES:
        answers = repaired = retried = either = 0
        for rec in records:
            if not rec.finished(stage):
                continue
            units = len(rec.segments or []) if stage == "diversify" else 1
            fixed = {r.subtask for r in rec.repairs if r.stage == stage and r.rule != REFINE_RULE}
            n_fixed = len(fixed & set(range(units))) if stage == "diversify" else int(bool(fixed))
            again = stage in rec.retried
            answers += units
            repaired += n_fixed
            retried += units if again else 0
            either += units if again else n_fixed
        out[stage] = {
            "answers": answers,
            "repaired": repaired,
            "retried": retried,
            "share": either / answers if answers else None,
        }
    return out


def _paraphrases(rec: EpisodeLabels, encode: Encoder) -> list[dict]:
    return [asdict(score_segment(s.label, s.paraphrases, encode)) for s in rec.segments or [] if s.paraphrases]


def _paraphrase_summary(scores: list[dict]) -> dict:
    def mean(key: str) -> float | None:
        vals = [s[key] for s in scores if s[key] is not None]
        return float(np.mean(vals)) if vals else None

    n = sum(s["paraphrases"] for s in scores)
    pairs = sum(s["paraphrases"] * (s["paraphrases"] - 1) // 2 for s in scores)
    return {
        "segments": len(scores),
        "paraphrases": n,
        "fidelity": mean("fidelity"),
        "diversity": mean("diversity"),
        "distinct_1": mean("distinct_1"),
        "distinct_2": mean("distinct_2"),
        "near_duplicate_pairs": sum(len(s["near_duplicates"]) for s in scores),
        "near_duplicate_share": sum(len(s["near_duplicates"]) for s in scores) / pairs if pairs else None,
        "lost_action_share": sum(len(s["lost_action"]) for s in scores) / n if n else None,
        "lost_object_share": sum(len(s["lost_object"]) for s in scores) / n if n else None,
    }


def evaluate(
    records: dict[int, EpisodeLabels],
    truth: Truth,
    arrays_of: Callable[[int], dict[str, np.ndarray]],
    *,
    min_segment_s: float,
    window_s: float,
    encode: Encoder | None,
    layout: StateLayout = LIBERO_LAYOUT,
) -> dict:
    """The eval record; `encode` None skips the paraphrase metrics; `layout`: the state's columns (refine.state)."""
    done = [r for i, r in sorted(records.items()) if r.status == "done" and r.segments]
    evaluated = [r for r in done if r.episode_index in truth.episodes]
    paraphrases = {r.episode_index: _paraphrases(r, encode) for r in done} if encode else {}
    per_episode = []
    moved = boundaries = 0
    effects = dict.fromkeys(REFINED, RefineEffect(0, 0, 0, 0))
    for rec in evaluated:
        gt = truth.episodes[rec.episode_index]
        methods = episode_methods(
            arrays_of(rec.episode_index),
            [(s.start_frame, s.end_frame) for s in rec.segments or []],
            gt.ranges,
            fps=rec.fps,
            layout=layout,
            where=f"{truth.path}: episode {rec.episode_index}",
            window_s=window_s,
            min_frames=min_frames_of(min_segment_s, rec.fps),
        )
        moved, boundaries = moved + methods.moved, boundaries + len(rec.segments) - 1
        effects = {m: effects[m] + methods.effects[m] for m in REFINED}
        per_episode.append(
            {
                "episode_index": rec.episode_index,
                "fps": rec.fps,
                "length": rec.length,
                "true_parts": len(gt.segments),
                "plan_parts": len(rec.plan or []),
                "true_ranges": [list(r) for r in gt.ranges],
                "methods": {name: score_ranges(ranges, gt.ranges, rec.fps) for name, ranges in methods.ranges.items()},
                "repairs": repair_counts([rec]),
                "paraphrases": paraphrases.get(rec.episode_index),
            }
        )
    count_ok = [e["plan_parts"] == e["true_parts"] for e in per_episode]
    pooled = {m: pool_scores([e["methods"][m] for e in per_episode]) for m in METHODS}
    vlm, refined = pooled["vlm"], pooled["vlm_refined"]
    before, after = vlm["boundary_error_frames"], refined["boundary_error_frames"]
    return {
        "ground_truth": str(truth.path),
        "settings": {
            "tolerances_s": list(TOLERANCES_S),
            "refine_window_s": window_s,
            "min_segment_s": min_segment_s,
            "near_duplicate_cosine": NEAR_DUPLICATE_COSINE,
        },
        "episodes": {
            "labelled": len(records),
            "done": len(done),
            "evaluated": len(evaluated),
            "done_without_truth": [r.episode_index for r in done if r.episode_index not in truth.episodes],
            "truth_not_done": sorted(set(truth.episodes) - {r.episode_index for r in done}),
        },
        "methods": pooled,
        "refinement": {
            "window_s": window_s,
            "boundaries": boundaries,
            "moved": moved,
            "labels_already_refined": sum(r.rule == REFINE_RULE for rec in evaluated for r in rec.repairs),
            "boundary_error_frames": {
                "unrefined": before,
                "refined": after,
                "change": after - before if before is not None and after is not None else None,
            },
            "per_method": {m: {**asdict(e), "worse_share": e.worse_share} for m, e in effects.items()},
        },
        "plan": {
            "episodes": len(per_episode),
            "count_accuracy": sum(count_ok) / len(count_ok) if count_ok else None,
            "mean_abs_count_error": float(np.mean([abs(e["plan_parts"] - e["true_parts"]) for e in per_episode]))
            if per_episode
            else None,
        },
        "repairs": repair_counts(list(records.values())),
        "paraphrases": _paraphrase_summary([s for scores in paraphrases.values() for s in scores]) if encode else None,
        "per_episode": per_episode,
    }
