"""labels.jsonl: the single source of truth of a run, one EpisodeLabels record per line.

The records hold only what decides the outputs (no clock times: those are in summary.json and
the request cache), so an interrupted and resumed run writes the same bytes as an uninterrupted
one. Datasets are exported from these records plus the source; the file is rewritten atomically
(temp file + rename) after every batch, so a killed run leaves the last complete version and a
rerun continues from it.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from tread_local.backends.base import SamplingSettings
from tread_local.repair import Repair
from tread_local.video import VideoSampling

STAGES = ("decompose", "segment", "diversify")
Stage = Literal["decompose", "segment", "diversify"]


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Provenance(_Record):
    """How one stage's answer was produced."""

    card: str
    weights: str
    # The LoRA adapter folder applied on top of `weights`; left out of the JSON when none was.
    adapter: str | None = Field(None, exclude_if=lambda v: v is None)
    backend: str
    prompt_sha256: str  # of the stage's template files (and few-shot set for segment)
    sampling: SamplingSettings
    tread_version: str


class Usage(_Record):
    requests: int = 0
    prompt_tokens: int = 0
    cached_tokens: int = 0  # of the prompt tokens, those the engine's prefix cache served (vLLM reports it)
    completion_tokens: int = 0


class Segment(_Record):
    label: str  # the stage-1 sub-task
    start_s: float  # seconds from the episode's first frame
    end_s: float
    start_frame: int  # inclusive
    end_frame: int  # exclusive
    paraphrases: list[str] = Field(default_factory=list)  # stage 3, all k kept
    chosen: str | None = None  # the paraphrase that is D_H's task


class EpisodeLabels(_Record):
    episode_index: int
    instruction: str
    fps: float
    length: int  # frames
    status: Literal["pending", "done", "failed"] = "pending"
    failed_stage: Stage | None = None
    error: str | None = None
    plan: list[str] | None = None  # stage 1
    answered_times: list[tuple[float, float]] | None = None  # stage 2, as answered (seconds)
    video: VideoSampling | None = None  # what stage 2 was shown
    segments: list[Segment] | None = None  # stage 2 after repair, + stage 3
    repairs: list[Repair] = Field(default_factory=list)
    retried: dict[Stage, str] = Field(default_factory=dict)  # why a stage's first answer was rejected
    provenance: dict[Stage, Provenance] = Field(default_factory=dict)
    usage: dict[Stage, Usage] = Field(default_factory=dict)

    def finished(self, stage: Stage) -> bool:
        return stage in self.provenance

    def fail(self, stage: Stage, error: str) -> None:
        self.status, self.failed_stage, self.error = "failed", stage, error


class LabelsError(ValueError):
    pass


def read_labels(path: Path) -> dict[int, EpisodeLabels]:
    records: dict[int, EpisodeLabels] = {}
    if not path.exists():
        return records
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = EpisodeLabels.model_validate_json(line)
        except ValidationError as e:
            err = e.errors()[0]
            raise LabelsError(f"{path}:{n}: field '{'.'.join(map(str, err['loc']))}': {err['msg']}") from None
        records[rec.episode_index] = rec
    return records


def write_atomic(path: Path, text: str) -> None:
    """Write text to path via a temp file in the same folder and an atomic rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_labels(path: Path, records: dict[int, EpisodeLabels]) -> None:
    lines = (records[i].model_dump_json() for i in sorted(records))
    write_atomic(path, "".join(line + "\n" for line in lines))


def dump_json(path: Path, data: object) -> None:
    write_atomic(path, json.dumps(data, indent=2) + "\n")
