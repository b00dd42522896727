"""Benchmark the kinematic segmenter and refinement against ground truth (prints numbers; asserts nothing).

For each data set: physics demos (tread_local.physics_data, simulated in the robosuite side venv without
cameras; the `heldout` split's tasks and seed are not the ones the segmenter was developed on) and the
procedural sample data. Side by side, pooled as `tread eval` pools them: uniform and kinematic with the
true count, kinematic with its own count (boundary error, F1@0.25/0.5, mean IoU); then refinement applied to
the true boundaries perturbed by Gaussian noise (sigma 0.3 s and 0.8 s, a stand-in VLM with the true count):
mean boundary error before and after, and the share of boundaries it moved, made better and made worse.

    .venv/bin/python scripts/bench_kinematic.py [--split heldout] [--episodes 24] [--procedural 40]
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import numpy as np
from rich.console import Console
from rich.table import Table

from tread_local.config import RefineSection, SegmentSection
from tread_local.eval.evaluate import episode_methods, pool_scores, score_ranges
from tread_local.eval.metrics import RefineEffect, ranges_from_boundaries
from tread_local.physics_data import simulate, split_specs
from tread_local.repair import min_frames
from tread_local.sample_data import sample_episodes

METHODS = ("uniform@true", "kinematic@true", "kinematic@own")
SIGMAS_S = (0.3, 0.8)
NOISE_SEED = 0


def noisy(truth: list[tuple[int, int]], sigma_frames: float, rng: np.random.Generator, shortest: int) -> list:
    """The true ranges with every inner boundary moved by N(0, sigma) frames, kept in order and shortest apart
    (as stage 2's repair would keep them)."""
    length = truth[-1][1]
    moved = sorted(round(s + rng.normal(0.0, sigma_frames)) for s, _ in truth[1:])
    bounds: list[int] = []
    for k, b in enumerate(moved):
        lo = (bounds[-1] if bounds else 0) + shortest
        hi = length - shortest * (len(moved) - k)
        bounds.append(int(min(max(b, lo), hi)))
    return ranges_from_boundaries(bounds, length)


def measure(name: str, episodes: Sequence[tuple[dict, list[tuple[int, int]], int]], console: Console) -> None:
    """episodes: (arrays, true ranges, fps) each."""
    refine, shortest_s = RefineSection(), SegmentSection().min_segment_s
    rng = np.random.default_rng(NOISE_SEED)
    scores: dict[str, list[dict]] = {m: [] for m in METHODS}
    noise: dict[float, dict] = {s: {"before": [], "after": [], "effect": RefineEffect(0, 0, 0, 0)} for s in SIGMAS_S}
    for i, (arrays, truth, fps) in enumerate(episodes):
        shortest = min_frames(shortest_s, fps)
        common = {"fps": fps, "layout": refine.state, "where": f"{name}: episode {i}", "min_frames": shortest}
        methods = episode_methods(arrays, truth, truth, window_s=refine.window_s, **common)
        for m in METHODS:
            scores[m].append(score_ranges(methods.ranges[m], truth, fps))
        for sigma in SIGMAS_S:
            vlm = noisy(truth, sigma * fps, rng, shortest)
            run = episode_methods(arrays, vlm, truth, window_s=refine.window_s, **common)
            noise[sigma]["before"].append(score_ranges(vlm, truth, fps))
            noise[sigma]["after"].append(score_ranges(run.ranges["vlm_refined"], truth, fps))
            noise[sigma]["effect"] += run.effects["vlm"]

    table = Table("method", "parts", "err s", "F1@0.25", "F1@0.5", "IoU", title=f"{name}: {len(episodes)} episodes")
    for m in METHODS:
        p = pool_scores(scores[m])
        table.add_row(
            m, f"{p['mean_parts']:.1f}", f"{p['boundary_error_s']:.3f}", f"{p['f1']['0.25']:.3f}",
            f"{p['f1']['0.5']:.3f}", f"{p['iou']:.3f}",
        )  # fmt: skip
    console.print(table)
    table = Table(
        "noise sigma", "err s before", "err s after", "moved", "better", "worse", "worse share",
        title=f"{name}: refinement (window {refine.window_s:g} s) of the true boundaries plus noise",
    )  # fmt: skip
    for sigma, n in noise.items():
        e = n["effect"]
        before, after = pool_scores(n["before"]), pool_scores(n["after"])
        table.add_row(
            f"{sigma:g} s", f"{before['boundary_error_s']:.3f}", f"{after['boundary_error_s']:.3f}",
            f"{e.moved}/{e.paired}", str(e.better), str(e.worse), f"{e.worse_share:.1%}",
        )  # fmt: skip
    console.print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="heldout", help="physics_data split (dev, heldout)")
    parser.add_argument("--episodes", type=int, default=24, help="physics episodes")
    parser.add_argument("--procedural", type=int, default=40, help="procedural sample episodes (seed 123, 10 fps)")
    args = parser.parse_args()
    console = Console(width=120)
    physics = [
        (ep.arrays, [(s.start_frame, s.end_frame) for s in ep.segments], ep.fps)
        for ep in simulate(split_specs(args.split, args.episodes), cameras=())
    ]
    measure(f"physics {args.split}", physics, console)
    procedural = [
        (ep.arrays, [(s.start_frame, s.end_frame) for s in ep.segments], ep.fps)
        for ep in sample_episodes(episodes=args.procedural, seed=123, fps=10, cameras=())
    ]
    measure("procedural sample data", procedural, console)


if __name__ == "__main__":
    main()
