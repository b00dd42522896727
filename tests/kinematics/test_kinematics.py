"""The kinematic segmenter and refinement (tread_local/kinematics/): change points on hand-made signals, a scripted
trace with known boundaries, state layouts, and properties under hypothesis (boundaries ordered, inside the
episode, the count respected, segments at least min_frames long; refinement moving only to events in its window)."""

from __future__ import annotations

import itertools
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tread_local.config import load_config
from tread_local.errors import ConfigError
from tread_local.eval.metrics import RefineEffect, refinement_effect
from tread_local.kinematics import (
    LIBERO_LAYOUT,
    KinematicsError,
    StateLayout,
    events,
    kinematic_boundaries,
    refine_starts,
    signals,
)
from tread_local.kinematics.changepoints import optimal_partitions

FPS = 10


def _min_jerk(n: int) -> np.ndarray:
    tau = np.arange(1, n + 1) / n
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def _trace(moves: list[tuple[tuple[float, float, float], int, int]], close_at: int | None = None) -> dict:
    """A scripted arm: each move (displacement in metres, frames, then frames held still); the gripper closes at
    frame close_at. Returns the arrays (LIBERO's layout) and, under "starts", the frame each move sets off (the
    frame whose action moves the arm: the state of the next one is the first displaced)."""
    pos, rows, starts = np.zeros(3), [np.zeros(3)], []
    for delta, frames, hold in moves:
        starts.append(len(rows) - 1)
        start = pos.copy()
        for s in _min_jerk(frames):
            rows.append(start + np.asarray(delta) * s)
        pos = start + np.asarray(delta)
        rows += [pos.copy()] * hold
    state = np.zeros((len(rows), 8), np.float32)
    state[:, :3] = np.array(rows)
    state[:, 6], state[:, 7] = 0.04, -0.04
    action = np.zeros((len(rows), 7), np.float32)
    action[:, 6] = -1.0
    if close_at is not None:
        action[close_at:, 6] = 1.0
        state[close_at + 3 :, 6], state[close_at + 3 :, 7] = 0.02, -0.02  # holding an object
    return {"observation.state": state, "action": action, "starts": starts}


# approach (across and down a little), descend, [grasp: close at 25, hold], lift, carry across
PICK = [((0.2, 0.1, -0.02), 10, 3), ((0.0, 0.0, -0.1), 8, 10), ((0.0, 0.0, 0.12), 8, 2), ((-0.25, 0.1, 0.0), 12, 4)]


def _sig(arrays: dict, layout: StateLayout = LIBERO_LAYOUT):
    return signals(arrays, FPS, layout, "trace")


def test_changepoints_recover_steps_exactly_and_the_penalty_counts_them():
    feats = np.concatenate([np.zeros(10), np.ones(7), np.full(12, -1.0), np.zeros(5)])[:, None]
    found = optimal_partitions(feats, 6, min_frames=2)
    assert found.bounds[3] == [10, 17, 29] and found.costs[3] == pytest.approx(0.0)
    assert all(a >= b - 1e-9 for a, b in zip(found.costs, found.costs[1:], strict=False))  # more parts, less cost
    assert found.best(penalty=0.5) == [10, 17, 29]  # a fourth step would not pay for itself
    assert found.best(penalty=1e6) == []


def _l2(x: np.ndarray, edges: list[int]) -> float:
    return float(sum(((x[a:b] - x[a:b].mean(axis=0)) ** 2).sum() for a, b in itertools.pairwise(edges)))


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.lists(st.integers(-3, 3), min_size=2, max_size=2), min_size=1, max_size=11),
    st.integers(1, 4),
    st.integers(1, 3),
)
def test_changepoints_are_the_least_cost_of_every_segmentation(rows, max_parts, min_frames):
    """Against brute force: every way to cut T <= 11 frames into k parts of >= min_frames frames."""
    x = np.array(rows, dtype=np.float64) / 2
    t = len(x)
    found = optimal_partitions(x, max_parts, min_frames)
    for k in range(1, max_parts + 1):
        every = [
            [0, *cuts, t]
            for cuts in itertools.combinations(range(1, t), k - 1)
            if all(b - a >= min_frames for a, b in itertools.pairwise([0, *cuts, t]))
        ]
        if not every:
            assert found.costs[k - 1] == np.inf and found.bounds[k - 1] == []
            continue
        least = min(_l2(x, edges) for edges in every)
        assert found.costs[k - 1] == pytest.approx(least, abs=1e-9)
        assert _l2(x, [0, *found.bounds[k - 1], t]) == pytest.approx(least, abs=1e-9)


def test_changepoints_memory_grows_with_the_episode_not_its_square():
    """A 3,000-frame episode (5 minutes at 10 fps): a T x T table of costs alone would be 72 MB."""
    x = np.repeat(np.eye(4), 750, axis=0)
    tracemalloc.start()
    try:
        found = optimal_partitions(x, 4, min_frames=5)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert found.bounds[3] == [750, 1500, 2250]
    assert peak < 8e6


def test_segmenter_finds_the_scripted_boundaries():
    arrays = _trace(PICK, close_at=25)
    starts = arrays["starts"]
    assert starts == [0, 13, 31, 41]
    truth = [13, 25, 31, 41]  # descend, grasp (the close, in the hold after the descent), lift, carry
    length = len(arrays["action"])
    sig = _sig(arrays)
    assert kinematic_boundaries(sig, length=length, parts=len(truth) + 1, min_frames=2) == truth
    # its own count: the grasp and the moves in hand; the free turn from the approach into the descent (a turn
    # weighted 1/2 against a turn in hand, CARRY_WEIGHT^2) does not pay the penalty of one more boundary
    assert kinematic_boundaries(sig, length=length, parts=None, min_frames=2) == [25, 31, 41]
    assert kinematic_boundaries(sig, length=length, parts=2, min_frames=2)[0] in truth


# in hand from the start: lift, carry across, lower [release: open at 34, in the hold], retreat up and back
PLACE = [((0.0, 0.0, 0.1), 8, 2), ((0.25, 0.1, 0.0), 12, 2), ((0.0, 0.0, -0.1), 8, 6), ((0.0, -0.02, 0.08), 6, 2)]


def test_with_few_parts_a_turn_in_hand_is_kept_before_a_free_one():
    """The sample data's place-phase shape: with three parts, lift | carry | lower-release-retreat. The retreat's
    reversal is the sharpest turn, but a free one (after the release), so the carried turns are kept instead."""
    arrays = _trace(PLACE, close_at=0)
    assert arrays["starts"] == [0, 10, 24, 38]
    arrays["action"][34:, 6] = -1.0
    arrays["observation.state"][37:, 6], arrays["observation.state"][37:, 7] = 0.04, -0.04  # let go
    length = len(arrays["action"])
    sig = _sig(arrays)
    assert kinematic_boundaries(sig, length=length, parts=3, min_frames=2) == [10, 24]
    assert kinematic_boundaries(sig, length=length, parts=5, min_frames=2) == [10, 24, 34, 38]


def test_without_a_state_the_episode_is_cut_evenly():
    arrays = {"action": _trace(PICK)["action"]}
    assert kinematic_boundaries(_sig(arrays), length=50, parts=4, min_frames=2) == [12, 25, 38]


def test_a_layout_names_other_columns_and_missing_ones_are_an_error():
    arrays = _trace(PICK, close_at=25)
    state, length = arrays["observation.state"], len(arrays["action"])
    moved = np.concatenate([np.zeros((length, 2), np.float32), state], axis=1)  # position now at 2:5
    layout = StateLayout(position=(2, 5), gripper_state=(8, 10), gripper_command=6)
    other = {"observation.state": moved, "action": arrays["action"]}
    expected = kinematic_boundaries(_sig(arrays), length=length, parts=5, min_frames=2)
    assert kinematic_boundaries(_sig(other, layout), length=length, parts=5, min_frames=2) == expected
    with pytest.raises(KinematicsError, match=r"trace: field 'observation.state': 2 columns, but .* columns 0:3"):
        _sig({"observation.state": state[:, :2]})
    with pytest.raises(KinematicsError, match=r"trace: field 'action': 7 columns, .* gripper_command is column 9"):
        _sig(arrays, StateLayout(gripper_command=9))
    assert _sig(arrays, StateLayout(gripper_command=None, gripper_state=None)).command is None
    with pytest.raises(ValueError, match="must be 3 columns"):
        StateLayout(position=(0, 2))


def test_refinement_moves_to_a_clear_gripper_event_only():
    arrays = _trace(PICK, close_at=25)
    length = len(arrays["action"])
    sig = _sig(arrays)
    found = events(sig, length)
    assert [(e.frame, e.kind) for e in found] == [(25, "gripper"), (31, "set_off")]
    # 24 is 1 from the close and 7 from the lift's set-off: moved; 28 is 3 and 3 away: ambiguous, left alone
    starts, snaps = refine_starts([0, 13, 24, 50], found, fps=FPS, length=length, window_s=0.5, min_frames=2)
    assert starts == [0, 13, 25, 50] and [(s.boundary, s.old, s.new, s.kind) for s in snaps] == [(2, 24, 25, "gripper")]
    assert refine_starts([0, 28], found, fps=FPS, length=length, window_s=0.5, min_frames=2)[0] == [0, 28]
    assert refine_starts([0, 33], found, fps=FPS, length=length, window_s=0.5, min_frames=2)[0] == [0, 31]
    assert refine_starts([0, 18], found, fps=FPS, length=length, window_s=0.5, min_frames=2)[0] == [0, 18]  # too far
    # 25 would leave a 1-frame segment before 26
    assert refine_starts([0, 24, 26], found, fps=FPS, length=length, window_s=0.5, min_frames=3)[0][1] == 24


def test_refinement_effect_counts_moves_against_their_true_boundary():
    truth, before, after = [(0, 10), (10, 20), (20, 30)], [(0, 8), (8, 24), (24, 30)], [(0, 10), (10, 26), (26, 30)]
    assert refinement_effect(before, after, truth) == RefineEffect(paired=2, moved=2, better=1, worse=1)
    assert (RefineEffect(2, 2, 1, 1) + RefineEffect(3, 0, 0, 0)).worse_share == pytest.approx(0.2)
    with pytest.raises(ValueError, match="number of boundaries"):
        refinement_effect(before, [(0, 30)], truth)


@st.composite
def traces(draw):
    """A random scripted episode: 1-6 moves in random directions, with random holds, maybe a gripper flip."""
    moves = [
        (
            tuple(draw(st.floats(-0.2, 0.2)) for _ in range(3)),
            draw(st.integers(2, 15)),
            draw(st.integers(0, 8)),
        )
        for _ in range(draw(st.integers(1, 6)))
    ]
    arrays = _trace(moves)
    length = len(arrays["action"])
    close = draw(st.one_of(st.none(), st.integers(1, length - 1)))
    if close is not None:
        arrays["action"][close:, 6] = 1.0
    return arrays, length


@settings(max_examples=80, deadline=None)
@given(traces(), st.integers(1, 12), st.integers(1, 6))
def test_segmenter_boundaries_are_ordered_inside_and_counted(trace, parts, min_frames):
    arrays, length = trace
    sig = _sig(arrays)
    for count in (parts, None):
        bounds = kinematic_boundaries(sig, length=length, parts=count, min_frames=min_frames)
        edges = [0, *bounds, length]
        assert all(0 < b < length for b in bounds)
        assert all(b - a >= min(min_frames, length) for a, b in itertools.pairwise(edges))
        if count is not None:
            # exactly the count where it fits min_frames each, else as many as fit
            assert len(bounds) == min(count, max(1, length // min_frames)) - 1


@settings(max_examples=80, deadline=None)
@given(traces(), st.lists(st.integers(1, 400), max_size=8), st.floats(0.1, 2.0), st.integers(1, 4))
def test_refinement_keeps_order_and_moves_only_to_events_in_its_window(trace, raw, window_s, min_frames):
    arrays, length = trace
    bounds = sorted({b for b in raw if min_frames <= b <= length - min_frames})
    edges = [0, *bounds, length]
    if any(b - a < min_frames for a, b in itertools.pairwise(edges)):
        bounds = []
    found = events(_sig(arrays), length)
    starts, snaps = refine_starts([0, *bounds], found, fps=FPS, length=length, window_s=window_s, min_frames=min_frames)
    new = [*starts, length]
    assert starts[0] == 0 and len(starts) == len(bounds) + 1
    assert all(b - a >= min_frames for a, b in itertools.pairwise(new))
    frames = {e.frame for e in found}
    for s in snaps:
        assert s.new in frames and abs(s.new - s.old) <= round(window_s * FPS)
    assert len({s.new for s in snaps}) == len(snaps)  # an event takes at most one boundary
    unmoved = {s.boundary for s in snaps}
    assert all(starts[k] == bounds[k - 1] for k in range(1, len(starts)) if k not in unmoved)


def test_the_run_config_names_the_layout_and_rejects_a_bad_one():
    cfg = load_config(None, {"dataset": "d", "refine.state.position": [2, 5], "refine.state.gripper_command": None})
    assert cfg.refine.state == StateLayout(position=(2, 5), gripper_command=None)
    with pytest.raises(ConfigError, match=r"field 'refine.state': .*position \(0, 2\): must be 3 columns"):
        load_config(None, {"dataset": "d", "refine.state.position": [0, 2]})
