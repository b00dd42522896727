"""An episode's labels as lerobot 0.6's language rows (D_L, tread_local.formats.lerobot_v3.language), as
lerobot-annotate emits them (src/lerobot/annotations/steerable_pipeline/modules/plan_subtasks_memory.py):

- `subtask` (role assistant) at each segment's first frame: the segments tile the episode from its first frame
  (tread_local.repair), so exactly one sub-task is active at every frame;
- `plan` (role assistant) at the same frames: the numbered sub-tasks still to do, the current one first (no model
  call: stage 1's plan as stage 2 placed it);
- `task_aug` (role user) at the first frame, where stage 3 rephrased the instruction or stage 1 derived the task
  from the video: the task the stages worked from first (the instruction, or the derived task in its place), then
  its rephrasings (lerobot's task resolver draws among them, so a placeholder instruction is not trained on).
"""

from __future__ import annotations

from tread_local.formats.lerobot_v3.language import FrameRow
from tread_local.labels import EpisodeLabels


def language_rows(rec: EpisodeLabels) -> list[FrameRow]:
    """The persistent rows of a done episode."""
    assert rec.status == "done" and rec.segments, f"episode {rec.episode_index}: not done"
    rows: list[FrameRow] = []
    if rec.task_paraphrases or rec.task:
        tasks = dict.fromkeys(text.strip() for text in [rec.task_text, *rec.task_paraphrases])
        rows += [FrameRow(0, "task_aug", "user", text) for text in tasks if text]
    segments = rec.segments
    for i, seg in enumerate(segments):
        plan = "\n".join(f"{n}. {s.label}" for n, s in enumerate(segments[i:], start=1))
        rows += [
            FrameRow(seg.start_frame, "subtask", "assistant", seg.label),
            FrameRow(seg.start_frame, "plan", "assistant", plan),
        ]
    return rows
