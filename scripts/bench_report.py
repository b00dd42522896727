"""Benchmark `tread report` on N synthetic episodes: seconds to build, files and bytes written, the
size of what the overview page loads, and (with --browser) how long headless Chromium takes to
open the overview and page through its table.

The episodes are made in memory (drawn frames, a random-walk arm state, a gripper that closes once
and opens once), with labels of 2-5 segments, three paraphrases each, 5% failed episodes, and
ground truth near the labels' boundaries; the eval record comes from tread_local.eval.evaluate as in
`tread report`. Not a test: prints numbers.

    .venv/bin/python scripts/bench_report.py --episodes 2000
    .venv/bin/python scripts/bench_report.py --episodes 200 --previews --browser
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tread_local.config import RefineSection, SegmentSection
from tread_local.episodes import Episode, FrameReader
from tread_local.eval.evaluate import evaluate
from tread_local.eval.ground_truth import GroundTruthEpisode, GroundTruthSegment, Truth
from tread_local.labels import EpisodeLabels, Segment
from tread_local.report.build import build_report
from tread_local.report.media import MediaSettings

CAMERA = "observation.images.image"
FPS = 10.0
TASKS = [
    "put the red cube on the plate",
    "stack the green block on the blue block",
    "push the disc next to the bowl",
    "put the yellow block in the box",
    "move the mug to the left",
]
STEPS = ["reach the object", "grasp the object", "lift the object", "move it over the target", "place it down"]


def _frames(seed: int, size: int) -> FrameReader:
    yy, xx = np.mgrid[0:size, 0:size]
    base = np.stack([xx * 255 // size, yy * 255 // size, np.full_like(xx, (seed * 37) % 255)], axis=-1).astype(np.uint8)

    def read(camera: str, indices: Sequence[int]) -> np.ndarray:  # a gradient, a square moving along its diagonal
        out = np.repeat(base[None], len(indices), axis=0)
        for n, i in enumerate(indices):
            c = int(size * (0.2 + 0.6 * ((i * 3 + seed) % 100) / 100))
            out[n, max(0, c - 8) : c + 8, max(0, c - 8) : c + 8] = (240, 40, 40)
        return out

    return read


def _arrays(length: int, rng: np.random.Generator):
    state = np.cumsum(rng.normal(0, 0.01, (length, 8)), axis=0).astype(np.float32)
    action = np.zeros((length, 7), np.float32)
    action[:, 6] = -1.0
    action[length // 3 : 2 * length // 3, 6] = 1.0
    return lambda: {"observation.state": state, "action": action}


def synthetic(n: int, size: int, seed: int = 0) -> tuple[dict[int, EpisodeLabels], dict[int, Episode], Truth]:
    rng = np.random.default_rng(seed)
    records, episodes, truth = {}, {}, {}
    for i in range(n):
        length = int(rng.integers(60, 200))
        parts = int(rng.integers(2, 6))
        bounds = sorted(rng.choice(np.arange(10, length - 10), parts - 1, replace=False).tolist())
        edges = [0, *bounds, length]
        task = TASKS[i % len(TASKS)]
        episodes[i] = Episode("synthetic", i, task, FPS, length, (CAMERA,), _frames(i, size), _arrays(length, rng))
        labels = [STEPS[k % len(STEPS)] for k in range(parts)]
        truth[i] = GroundTruthEpisode(
            episode_index=i,
            segments=tuple(
                GroundTruthSegment(label=lab, start_frame=a, end_frame=b)
                for lab, a, b in zip(labels, edges, edges[1:], strict=False)
            ),
        )
        if i % 20 == 7:  # 5% failed
            records[i] = EpisodeLabels(
                episode_index=i,
                instruction=task,
                fps=FPS,
                length=length,
                status="failed",
                failed_stage="segment",
                error="segment answer invalid (synthetic)",
                plan=labels,
            )
            continue
        shifted = [0, *(min(length - 5, max(5, b + int(rng.integers(-3, 4)))) for b in bounds), length]
        segments = [
            Segment(
                label=lab,
                start_s=a / FPS,
                end_s=b / FPS,
                start_frame=a,
                end_frame=b,
                paraphrases=[f"now {lab}", f"{lab} carefully", f"please {lab}"],
                chosen=f"now {lab}",
            )
            for lab, a, b in zip(labels, shifted, shifted[1:], strict=False)
        ]
        records[i] = EpisodeLabels(
            episode_index=i,
            instruction=task,
            fps=FPS,
            length=length,
            status="done",
            plan=labels,
            answered_times=[(s.start_s, s.end_s) for s in segments],
            segments=segments,
        )
    return records, episodes, Truth(Path("synthetic_truth.jsonl"), truth, {i: i + 1 for i in truth})


def _browse(index: Path) -> tuple[float, float]:
    from tread_local.testing.headless_chromium import Chromium

    browser = Chromium()
    try:
        t0 = time.perf_counter()
        browser.open(index)
        loaded = time.perf_counter() - t0
        t0 = time.perf_counter()
        pages = browser.evaluate("""(() => { let n = 0; const next = document.getElementById('p-next');
            while (!next.disabled) { next.click(); n++; } return n; })()""")
        paging = (time.perf_counter() - t0) / max(1, pages)
        assert browser.errors() == [], browser.errors()
        return loaded, paging
    finally:
        browser.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--size", type=int, default=128, help="frame side, pixels")
    ap.add_argument("--previews", action="store_true", help="also encode the mp4 previews (the slow part)")
    ap.add_argument("--browser", action="store_true", help="time the overview in headless chromium")
    ap.add_argument("--out", type=Path, default=None, help="report folder (default: a temp folder)")
    args = ap.parse_args()

    t0 = time.perf_counter()
    records, episodes, truth = synthetic(args.episodes, args.size)
    made = time.perf_counter() - t0
    t0 = time.perf_counter()
    record = evaluate(
        records,
        truth,
        lambda i: episodes[i].arrays(),
        min_segment_s=SegmentSection().min_segment_s,
        window_s=RefineSection().window_s,
        encode=None,
    )  # a run's defaults
    evaluated = time.perf_counter() - t0
    scratch = None if args.out else Path(tempfile.mkdtemp(prefix="bench-report-"))
    out = args.out or scratch / "report"
    result = build_report(
        records, episodes, record, out, camera=CAMERA, truth=truth, media=MediaSettings(previews=args.previews)
    )
    segments = sum(len(r.segments or [1]) for r in records.values())
    print(
        f"episodes {result.episodes}, segments {segments}, previews {'on' if args.previews else 'off'}, frames "
        f"{args.size}x{args.size}"
    )
    print(
        f"synthetic data {made:.2f} s, eval {evaluated:.2f} s, report build {result.seconds:.2f} s "
        f"({1000 * result.seconds / result.episodes:.1f} ms per episode)"
    )
    print(
        f"written: {result.files} files, {result.bytes / 1e6:.2f} MB ({result.bytes / result.episodes / 1e3:.1f} KB "
        "per episode)"
    )
    overview = sum((out / f).stat().st_size for f in ("index.html", "episodes.js"))
    print(f"overview page: index.html + episodes.js {overview / 1e3:.1f} KB (the table shows 50 rows per page)")
    if args.browser:
        loaded, paging = _browse(result.index)
        print(f"chromium: overview loaded in {loaded:.2f} s; {paging * 1000:.1f} ms per table page")
    if scratch is not None:
        shutil.rmtree(scratch)  # give --out to keep the report


if __name__ == "__main__":
    main()
