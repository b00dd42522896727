"""tread eval: segmentation metrics on hand-made cases (the kinematic segmenter and refinement: test_kinematics.py),
paraphrase metrics with the real all-MiniLM-L6-v2, and the command on a run of
the sample data answered by an oracle that shifts every true boundary by 0.2 s."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import SHIFT_S, ShiftedTruth
from typer.testing import CliRunner

from tread_local.cli import app
from tread_local.config import load_config
from tread_local.eval.ground_truth import GroundTruthError, load_truth
from tread_local.eval.metrics import (
    boundary_error,
    boundary_match,
    mean_iou,
    ordered_matching,
    uniform_ranges,
)
from tread_local.eval.paraphrase import (
    action_and_object,
    distinct_n,
    minilm_encoder,
    score_segment,
)
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.labels import read_labels

# --- metrics: hand-made cases -----------------------------------------------------------------


def test_boundary_error_f1_and_iou_on_equal_counts():
    pred, true = [(0, 10), (10, 25), (25, 40)], [(0, 12), (12, 20), (20, 40)]
    err = boundary_error(pred, true, fps=10)
    assert (err.pairs, err.frames, err.seconds) == (2, 3.5, 0.35)  # |10-12| = 2, |25-20| = 5
    assert boundary_match(pred, true, 10, 0.25).f1 == 0.5  # 2.5 frames: only 10~12 matches
    assert boundary_match(pred, true, 10, 0.5).f1 == 1.0  # a distance of exactly the tolerance counts
    assert mean_iou(pred, true) == pytest.approx((10 / 12 + 8 / 15 + 15 / 20) / 3)


def test_unequal_counts_use_ordered_matching():
    pred, true = [(0, 10), (10, 30), (30, 40)], [(0, 29), (29, 40)]
    err = boundary_error(pred, true, fps=10)
    assert (err.pairs, err.frames) == (1, 1.0)  # 30 pairs with 29; 10 is left over
    m = boundary_match(pred, true, 10, 0.25)
    assert (m.matched, m.predicted, m.true, m.f1) == (1, 2, 1, pytest.approx(2 / 3))
    # IoU pairs (10,30)~(0,29) = 19/30 and (30,40)~(29,40) = 10/11, beating (0,10)~(0,29) = 10/29
    # with either; the third predicted segment counts as 0
    assert mean_iou(pred, true) == pytest.approx((19 / 30 + 10 / 11) / 3)


def test_no_inner_boundaries():
    one, three = [(0, 40)], [(0, 10), (10, 20), (20, 40)]
    assert boundary_match(one, one, 10, 0.5).f1 == 1.0 and mean_iou(one, one) == 1.0
    assert boundary_error(one, one, 10).frames is None
    assert boundary_error(one, three, 10).pairs == 0 and boundary_match(one, three, 10, 1.0).f1 == 0.0
    assert mean_iou(one, three) == pytest.approx(0.5 / 3)  # (0,40)~(20,40) is the best single pair


def test_ordered_matching_keeps_order_and_breaks_ties_early():
    assert ordered_matching([0, 100], [50], lambda a, b: abs(a - b)) == [(0, 0)]
    assert ordered_matching([10, 20, 30], [11, 29], lambda a, b: abs(a - b)) == [(0, 0), (2, 1)]
    assert ordered_matching([5], [1, 2, 9], lambda a, b: abs(a - b)) == [(0, 1)]  # |5-2| = 3 < |5-9| = 4
    assert uniform_ranges(10, 3) == [(0, 3), (3, 7), (7, 10)]


# --- paraphrases: the real model --------------------------------------------------------------


@pytest.fixture(scope="module")
def encode():
    return minilm_encoder()


def test_identical_paraphrases_are_perfectly_faithful_near_duplicates(encode):
    s = score_segment("grasp the red cube", ["grasp the red cube", "grasp the red cube"], encode)
    assert s.fidelity == pytest.approx(1.0, abs=1e-5) and s.diversity == pytest.approx(1.0, abs=1e-5)
    assert s.near_duplicates == [(0, 1)] and s.distinct_1 == 0.5 and s.lost_action == s.lost_object == []


def test_unrelated_paraphrases_score_lower_and_lose_the_object_and_action(encode):
    good = score_segment("grasp the red cube", ["grab the red block", "take hold of the red cube"], encode)
    bad = score_segment("grasp the red cube", ["the weather is sunny today", "open the blue door"], encode)
    assert good.fidelity > bad.fidelity + 0.3
    assert good.lost_action == good.lost_object == []  # grab ~ grasp, block ~ cube, take ~ grasp
    assert bad.lost_action == [0, 1] and bad.lost_object == [0, 1] and bad.near_duplicates == []


def test_action_object_rule():
    assert action_and_object("pick up the red cube") == ("pick", "cube")
    assert action_and_object("move the green disc to the left of the bowl") == ("move", "disc")
    assert action_and_object("put it in the box") == ("put", None)
    assert distinct_n(["a b a b"], 2) == pytest.approx(2 / 3)


# --- the command on the sample data ------------------------------------------------------------


def _relabel(dataset: Path, out: Path, **overrides) -> Path:
    cfg = load_config(None, {"dataset": str(dataset), "output": str(out), **overrides})
    relabel(cfg, make_backend=lend(ShiftedTruth(dataset)), export=False)
    return out


@pytest.fixture(scope="module")
def shifted_run(sample_dataset, tmp_path_factory):
    return _relabel(sample_dataset, tmp_path_factory.mktemp("eval") / "run")


def _eval(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(app, ["eval", *args])
    return result.exit_code, result.stdout, result.stderr


def test_eval_command_on_the_sample_data(sample_dataset, shifted_run, encode, tmp_path):
    code, out, err = _eval(
        "--dataset", str(sample_dataset), "--output", str(shifted_run), "--json", str(tmp_path / "e.json")
    )
    assert code == 0, err
    assert "VLM+refine" in out and "kinem. n=true" in out and "fidelity" in out
    record = json.loads((tmp_path / "e.json").read_text())
    assert record["episodes"]["evaluated"] == 4 and record["plan"]["count_accuracy"] == 1.0
    vlm = record["methods"]["vlm"]
    assert vlm["boundary_error_frames"] == pytest.approx(SHIFT_S * 10)  # 10 fps: every boundary 2 frames late
    assert vlm["f1"]["0.25"] == 1.0 and vlm["f1"]["0.5"] == 1.0
    # refinement moves late boundaries to the gripper events they belong to, and makes none worse
    per_method = record["refinement"]["per_method"]
    assert set(per_method) == {m for m in record["methods"] if m != "vlm_refined"}
    assert per_method["vlm"]["worse"] == 0 and per_method["vlm"]["better"] == per_method["vlm"]["moved"] > 0
    assert "kinem. own n" in out and "refinement made worse" in out
    assert record["methods"]["vlm_refined"]["boundary_error_frames"] < vlm["boundary_error_frames"]
    assert record["refinement"]["moved"] > 0
    assert record["repairs"]["segment"] == {"answers": 4, "repaired": 0, "retried": 0, "share": 0.0}
    p = record["paraphrases"]
    assert p["lost_action_share"] == 0.0 and p["lost_object_share"] == 0.0 and 0.5 < p["fidelity"] < 1.0


def test_refinement_in_the_run_is_recorded_and_matches_eval_time(sample_dataset, shifted_run, tmp_path):
    first = _relabel(sample_dataset, tmp_path / "a", refine={"kinematic": True})
    again = _relabel(sample_dataset, tmp_path / "b", refine={"kinematic": True})
    assert (first / "labels.jsonl").read_bytes() == (again / "labels.jsonl").read_bytes()
    code, _, err = _eval("--dataset", str(sample_dataset), "--output", str(first), "--no-paraphrases")
    assert code == 0, err
    record = json.loads((first / "eval.json").read_text())
    plain = read_labels(shifted_run / "labels.jsonl")
    snaps = [
        r for rec in read_labels(first / "labels.jsonl").values() for r in rec.repairs if r.rule == "kinematic_snap"
    ]
    assert snaps and record["refinement"]["labels_already_refined"] == len(snaps)
    # the run's refined segments are what eval-time refinement makes of the unrefined run's
    unrefined = json.loads(_eval_json(sample_dataset, shifted_run, tmp_path))
    for ep_plain, ep_refined in zip(unrefined["per_episode"], record["per_episode"], strict=True):
        assert ep_refined["methods"]["vlm"]["ranges"] == ep_plain["methods"]["vlm_refined"]["ranges"]
    assert not any(r.rule == "kinematic_snap" for rec in plain.values() for r in rec.repairs)


def _eval_json(dataset: Path, run: Path, tmp_path: Path) -> str:
    path = tmp_path / "plain.json"
    code, _, err = _eval("--dataset", str(dataset), "--output", str(run), "--no-paraphrases", "--json", str(path))
    assert code == 0, err
    return path.read_text()


# --- bad input ------------------------------------------------------------------------------------


def _segments_file(tmp_path: Path, *lines: str) -> Path:
    path = tmp_path / "truth.jsonl"
    path.write_text("".join(line + "\n" for line in lines))
    return path


@pytest.mark.parametrize(
    ("lines", "message"),
    [
        (
            ['{"episode_index": 0, "segments": [{"label": "a", "start_frame": 0, "end_frame": 5}]}', "{oops"],
            r"truth.jsonl:2: not valid JSON",
        ),
        (
            ['{"episode_index": 0, "segments": [{"label": "a", "start_frame": 0}]}'],
            r"truth.jsonl:1: field 'segments.0.end_frame': Field required",
        ),
        (
            [
                '{"episode_index": 0, "segments": [{"label": "a", "start_frame": 0, "end_frame": 5}, {"label": "b", '
                '"start_frame": 6, "end_frame": 9}]}'
            ],
            r"truth.jsonl:1: field 'segments': .*starts at frame 6 but the one before ends at 5",
        ),
        (
            ['{"episode_index": 0, "segments": [{"label": "a", "start_frame": 0, "end_frame": 5}]}'] * 2,
            r"truth.jsonl:2: field 'episode_index': episode 0 already given on line 1",
        ),
        (["[1, 2]"], r"truth.jsonl:1: a line must be a JSON object"),
    ],
)
def test_malformed_ground_truth_names_file_line_and_field(tmp_path, lines, message):
    with pytest.raises(GroundTruthError, match=message):
        load_truth(_segments_file(tmp_path, *lines))


def test_ground_truth_for_an_unknown_episode_is_one_line_error(sample_dataset, shifted_run, tmp_path):
    path = _segments_file(
        tmp_path, '{"episode_index": 99, "segments": [{"label": "a", "start_frame": 0, "end_frame": 5}]}'
    )
    code, out, err = _eval(
        "--dataset", str(sample_dataset), "--output", str(shifted_run), "--ground-truth", str(path), "--no-paraphrases"
    )
    assert code == 2 and out == ""
    assert err.strip().count("\n") == 0 and f"{path}:1: field 'episode_index': episode 99 is not in the dataset" in err


def test_ground_truth_of_the_wrong_length_is_refused(sample_dataset, shifted_run, tmp_path):
    path = _segments_file(
        tmp_path, '{"episode_index": 1, "segments": [{"label": "a", "start_frame": 0, "end_frame": 5}]}'
    )
    code, _, err = _eval(
        "--dataset", str(sample_dataset), "--output", str(shifted_run), "--ground-truth", str(path), "--no-paraphrases"
    )
    assert code == 2 and f"{path}:1: field 'segments': they end at frame 5, but episode 1" in err


def test_segments_format_and_sample_format_read_alike(sample_dataset, tmp_path):
    sample = load_truth(sample_dataset)
    lines = [
        json.dumps({"episode_index": i, "segments": [s.model_dump() for s in ep.segments]})
        for i, ep in sample.episodes.items()
    ]
    own = load_truth(_segments_file(tmp_path, *lines))
    assert own.episodes == sample.episodes and own.lines == sample.lines == {0: 1, 1: 2, 2: 3, 3: 4}


def test_no_evaluated_episode_gives_no_scores_rather_than_perfect_ones(shifted_run):
    """Without ground truth for any labelled episode nothing is scored: F1 is None, not the 1.0 an
    empty boundary match would give."""
    from tread_local.eval.evaluate import evaluate
    from tread_local.eval.ground_truth import Truth

    record = evaluate(
        read_labels(shifted_run / "labels.jsonl"),
        Truth(Path(), {}, {}),
        lambda i: {},
        min_segment_s=0.3,
        window_s=0.5,
        encode=None,
    )
    assert record["episodes"]["evaluated"] == 0
    for method in record["methods"].values():
        assert (
            method["episodes"] == 0 and set(method["f1"].values()) == {None} and method["boundary_error_frames"] is None
        )
