"""Build the default few-shot set for stage 2: prompts/fewshot/default/ (dataset) + default.yaml.

    .venv/bin/python scripts/make_fewshot_examples.py [--out prompts/fewshot]

Three short sample episodes of three different tasks (agent-view camera only), with their
ground-truth segments as the worked answers. Deterministic: rerunning rewrites the same YAML.
The seed differs from the sample dataset's (0), so the examples never show a query episode.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from tread_local.paths import PROMPTS_DIR
from tread_local.sample_data import AGENT_CAMERA, SampleEpisode, make_episode, write_sample_dataset

SEED = 1000
TASKS = ("place_on_plate", "push_next_to_bowl", "place_in_box")  # a 4-, a 2- and a 4-step plan
FPS = 10
DURATION_S = (3.0, 6.0)  # short examples keep the shared prompt prefix small
NAME = "default"


def pick_episode(task_number: int, task: str) -> SampleEpisode:
    """The first random episode of `task` whose duration lies in DURATION_S, rendered."""
    for attempt in range(1000):
        stream = [SEED, task_number, attempt]
        duration = make_episode(task, np.random.default_rng(stream), fps=FPS, cameras=()).duration
        if DURATION_S[0] <= duration <= DURATION_S[1]:  # same stream again, now rendered
            return make_episode(task, np.random.default_rng(stream), fps=FPS, cameras=(AGENT_CAMERA,))
    raise RuntimeError(f"no {task} episode of {DURATION_S[0]}-{DURATION_S[1]} s in 1000 attempts")


def few_shot_yaml(episodes: list[SampleEpisode]) -> str:
    """The YAML text; lists are written in flow style (JSON is valid YAML) to keep one example per few lines."""
    lines = [
        "# Few-shot examples for stage 2 (segment). Paths are relative to this file.",
        f"dataset: {NAME}",
        f"camera: {AGENT_CAMERA}",
        "examples:",
    ]
    for index, episode in enumerate(episodes):
        segments = episode.trajectory.segments
        lines += [
            f"  - episode: {index}",
            f"    plan: {json.dumps([s.label for s in segments])}",
            f"    segments: {json.dumps([[s.start_s, s.end_s] for s in segments])}",
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=PROMPTS_DIR / "fewshot", help="folder for <name>/ and <name>.yaml")
    args = ap.parse_args()
    episodes = [pick_episode(n, task) for n, task in enumerate(TASKS)]
    dataset = write_sample_dataset(args.out / NAME, episodes)
    (args.out / f"{NAME}.yaml").write_text(few_shot_yaml(episodes))
    size = sum(p.stat().st_size for p in dataset.rglob("*") if p.is_file())
    print(f"{args.out / f'{NAME}.yaml'}: {len(episodes)} examples; {dataset}: {size / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
