"""Answers that are valid JSON but wrong: written rules detect them, repair them where a rule
exists, otherwise the episode's requests are asked once more with another seed, then it fails.
Nothing that breaks a rule is written silently."""

from __future__ import annotations

import json
from concurrent.futures import Future

import pytest
from conftest import CountingBackend, SchemaAnswers

from tread_local.backends.base import Backend, answered
from tread_local.config import load_config
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.labels import read_labels
from tread_local.query import Answer, Request
from tread_local.repair import RepairRejected, repair_paraphrases, repair_plan

PLAN = ["grasp the red block", "place it on the plate"]


def test_repeated_consecutive_subtasks_are_merged_and_recorded():
    plan, repairs = repair_plan(["grasp the cup", "Grasp the cup.", "lift it", "grasp the cup"], capacity=10)
    assert plan == ["grasp the cup", "lift it", "grasp the cup"]  # only a repeat of the one before is merged
    assert [(r.stage, r.rule, r.subtask) for r in repairs] == [("decompose", "merged_repeat", 1)]


@pytest.mark.parametrize(
    ("subtasks", "message"), [([], "no sub-task"), ([f"step {i}" for i in range(50)], "50 sub-tasks")]
)
def test_an_empty_plan_or_one_the_episode_cannot_hold_is_rejected(subtasks, message):
    with pytest.raises(RepairRejected, match=message):
        repair_plan(subtasks, capacity=16)


def test_paraphrases_identical_to_the_label_empty_or_repeated_are_dropped():
    kept, repairs = repair_paraphrases(
        "grasp the cup", ["Grasp the cup!", "take hold of the mug", "  ", "take hold of the mug"], subtask=2
    )
    assert kept == ["take hold of the mug"]
    assert [(r.rule, r.subtask) for r in repairs] == [("dropped_paraphrase", 2)] * 3
    assert ["the label" in repairs[0].detail, "empty" in repairs[1].detail, "paraphrase 1" in repairs[2].detail] == [
        True
    ] * 3
    with pytest.raises(RepairRejected, match="differs"):
        repair_paraphrases("grasp the cup", ["grasp  the CUP", "grasp the cup."], subtask=0)


class Scripted(Backend):
    """Answers the requests named in `script` (request id -> answer text) itself, the rest with the simplest
    valid answer."""

    def __init__(self, inner: Backend, script: dict[str, str]) -> None:
        self.inner, self.script = inner, script

    def submit(self, request: Request) -> Future[Answer]:
        if request.id in self.script:
            return answered(Answer(request.id, self.script[request.id], 10, 10, 0.0))
        return self.inner.submit(request)


def _plan(subtasks: list[str]) -> str:
    return json.dumps({"subtasks": subtasks})


def _segments(times: list[tuple[float, float]], plan: list[str] = PLAN) -> str:
    return json.dumps(
        {
            f"subtask_{i}": {"subtask": p, "start": s, "end": e}
            for i, (p, (s, e)) in enumerate(zip(plan, times, strict=True), 1)
        }
    )


def _paraphrases(*texts: str) -> str:
    return json.dumps({"paraphrases": list(texts)})


def _run(sample_dataset, tmp_path, script: dict[str, str], **overrides):
    cfg = load_config(
        None,
        {"dataset": str(sample_dataset), "output": str(tmp_path / "out"), "episodes": [0], "diversify": {"k": 2}}
        | overrides,
    )
    backend = CountingBackend(Scripted(SchemaAnswers(), script))
    summary = relabel(cfg, make_backend=lend(backend))
    return summary, read_labels(cfg.output_dir / "labels.jsonl")[0], [r.id for r in backend.requests]


GOOD = {
    "decompose/0/0": _plan(PLAN),
    "segment/0/0": _segments([(0.0, 1.5), (1.5, 3.0)]),
    "diversify/0/0": _paraphrases("pick up the red cube", "take the red block"),
    "diversify/0/1": _paraphrases("put it onto the plate", "set it down on the dish"),
}


def test_scripted_good_answers_pass_untouched(sample_dataset, tmp_path):
    summary, rec, sent = _run(sample_dataset, tmp_path, GOOD)
    assert rec.status == "done" and rec.plan == PLAN and not rec.retried
    assert not [r for r in rec.repairs if r.stage != "segment"] and summary.retried == {}
    assert not any(i.endswith("/retry") for i in sent)


def test_a_plan_of_50_subtasks_is_asked_once_more_with_another_seed(sample_dataset, tmp_path):
    script = GOOD | {"decompose/0/0": _plan([f"step {i}" for i in range(50)]), "decompose/0/0/retry": _plan(PLAN)}
    summary, rec, sent = _run(sample_dataset, tmp_path, script, decompose={"max_subtasks": 16})
    assert rec.status == "done" and rec.plan == PLAN
    assert "decompose" in rec.retried and "subtasks" in rec.retried["decompose"]  # the schema's max_items broke
    assert sent.count("decompose/0/0/retry") == 1 and summary.retried == {"decompose": 1}
    retry = rec.provenance["decompose"].sampling
    assert (retry.seed, retry.temperature) == (1, 0.7)  # greedy would only repeat the answer


def test_a_plan_longer_than_the_episode_holds_fails_after_one_retry(sample_dataset, tmp_path):
    long_plan = [f"step {i}" for i in range(16)]
    script = GOOD | {"decompose/0/0": _plan(long_plan), "decompose/0/0/retry": _plan(long_plan)}
    summary, rec, sent = _run(
        sample_dataset, tmp_path, script, decompose={"max_subtasks": 16}, segment={"min_segment_s": 2.0}
    )
    assert rec.status == "failed" and rec.failed_stage == "decompose"
    assert (
        "16 sub-tasks, more than the episode holds" in rec.error
        and "rejected again" in rec.error
        and "seed 1" in rec.error
    )
    assert "episode 0" in rec.error and summary.failed == 1
    assert sent.count("decompose/0/0") == 1 and sent.count("decompose/0/0/retry") == 1  # once more, not forever
    assert rec.plan is None and rec.segments is None  # nothing of the rejected answers was written


def test_all_boundaries_equal_is_retried_and_then_the_episode_fails(sample_dataset, tmp_path):
    script = GOOD | {"segment/0/0": _segments([(1.0, 1.0)] * 2), "segment/0/0/retry": _segments([(2.0, 2.0)] * 2)}
    _, rec, _ = _run(sample_dataset, tmp_path, script)
    assert rec.status == "failed" and rec.failed_stage == "segment" and "same interval" in rec.error
    assert rec.segments is None and not (tmp_path / "out" / "D_A").exists()


def test_segments_out_of_order_are_repaired_and_recorded(sample_dataset, tmp_path):
    script = GOOD | {"segment/0/0": _segments([(1.5, 3.0), (0.0, 1.5)])}
    _, rec, sent = _run(sample_dataset, tmp_path, script)
    assert rec.status == "done" and [s.label for s in rec.segments] == PLAN
    assert "reordered" in [r.rule for r in rec.repairs] and "segment/0/0/retry" not in sent


def test_a_paraphrase_identical_to_the_label_is_dropped_and_all_identical_is_retried(sample_dataset, tmp_path):
    script = GOOD | {
        "diversify/0/0": _paraphrases("Grasp the Red Block", "take the red block"),  # one left: repaired
        "diversify/0/1": _paraphrases("place it on the plate", "place it on the plate"),  # none left: retried
        "diversify/0/1/retry": _paraphrases("put it onto the plate", "set it down on the dish"),
        "diversify/0/0/retry": _paraphrases("pick up the red cube", "take the red block"),
    }
    _, rec, sent = _run(sample_dataset, tmp_path, script)
    assert rec.status == "done" and "paraphrases of segment 1 rejected" in rec.retried["diversify"]
    # The retry asked for the episode's requests again; its answers are the ones kept, checked by the same rules.
    assert rec.segments[0].paraphrases == ["pick up the red cube", "take the red block"]
    assert rec.segments[1].paraphrases == ["put it onto the plate", "set it down on the dish"]
    assert {"diversify/0/0/retry", "diversify/0/1/retry"} <= set(sent)
    assert all(s.chosen in s.paraphrases and s.chosen != s.label for s in rec.segments)


def test_one_paraphrase_left_is_kept_with_the_drops_recorded(sample_dataset, tmp_path):
    script = GOOD | {"diversify/0/0": _paraphrases("Grasp the Red Block", "take the red block")}
    _, rec, _ = _run(sample_dataset, tmp_path, script)
    assert rec.status == "done" and not rec.retried and rec.segments[0].paraphrases == ["take the red block"]
    assert [(r.rule, r.subtask) for r in rec.repairs if r.stage == "diversify"] == [("dropped_paraphrase", 0)]
