"""labels.jsonl: the single source of truth of a run, one EpisodeLabels record per line, in episode order.

The records hold only what decides the outputs (no clock times: those are in summary.json and
the request cache), so an interrupted and resumed run writes the same bytes as an uninterrupted
one. Datasets are exported from these records plus the source.

While a run works, each stage result is appended to the journal beside it (labels.journal.jsonl:
the episode's whole record after that stage, one flushed line), so label I/O is O(episodes). The
journal is compacted into labels.jsonl (a streaming merge: the last journal line of an episode
wins, written atomically, then the journal is removed) when a run opens the folder and when it
ends. A killed run leaves at most a partial last journal line, which is ignored: that stage result
is redone from the request cache. Compaction killed half-way leaves either the old labels.jsonl and
the journal, or the new one and the journal: compacting again gives the same bytes.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from tread_local.atomic import atomic_writer, write_atomic
from tread_local.errors import TreadError, first_problem
from tread_local.query import SamplingSettings
from tread_local.repair import Repair
from tread_local.video import VideoSampling

LABELS_FILE = "labels.jsonl"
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
    sampling: SamplingSettings  # as asked (a retry's: seed + 1)
    tread_version: str
    # The run settings the stage read (the camera and the stage's settings, by dotted name), and the
    # sha256 of everything that decides its answers and rules: these, the prompt, the model's
    # identity, the run's sampling. A rerun with another fingerprint redoes the stage and those after it.
    settings: dict[str, Any] = Field(default_factory=dict)
    fingerprint: str = ""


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
    paraphrases: list[str] = Field(default_factory=list)  # stage 3: k, less the duplicates repair dropped
    chosen: str | None = None  # the paraphrase that is D_H's task


class EpisodeLabels(_Record):
    episode_index: int
    instruction: str
    fps: float
    length: int  # frames
    # The run camera's Episode.frames_identity when the labels were made, {camera: identity}: a rerun that finds other
    # files there relabels the episode. Empty, and left out of the JSON, where it is unknown (labels written before
    # tread recorded it, frames that could not be read): unknown counts as not changed, and a rerun records it.
    frames_identity: dict[str, str] = Field(default_factory=dict, exclude_if=lambda v: not v)
    status: Literal["pending", "done", "failed"] = "pending"
    failed_stage: Stage | None = None
    error: str | None = None
    # stage 1 with decompose.derive_task: the task the video shows, which the later stages and D_L use in place of
    # `instruction`; left out of the JSON where none was derived
    task: str | None = Field(None, exclude_if=lambda v: v is None)
    plan: list[str] | None = None  # stage 1
    answered_times: list[tuple[float, float]] | None = None  # stage 2, as answered (seconds)
    video: VideoSampling | None = None  # what stage 2 was shown
    segments: list[Segment] | None = None  # stage 2 after repair, + stage 3
    # stage 3 with diversify.task_rephrasings > 0: rephrasings of the whole instruction (lerobot's task_aug rows);
    # left out of the JSON when none was asked
    task_paraphrases: list[str] = Field(default_factory=list, exclude_if=lambda v: not v)
    repairs: list[Repair] = Field(default_factory=list)
    retried: dict[Stage, str] = Field(default_factory=dict)  # why a stage's first answer was rejected
    provenance: dict[Stage, Provenance] = Field(default_factory=dict)
    usage: dict[Stage, Usage] = Field(default_factory=dict)

    @property
    def task_text(self) -> str:
        """The task the stages work from: the one derived from the video, else the instruction."""
        return self.task or self.instruction

    def finished(self, stage: Stage) -> bool:
        return stage in self.provenance

    def fail(self, stage: Stage, error: str) -> None:
        self.status, self.failed_stage, self.error = "failed", stage, error

    def reopen(self, stage: Stage) -> None:
        """Forget what `stage` and the stages after it wrote (and a failure in them): the episode is
        pending from `stage` on, as if they had never run."""
        later = STAGES[STAGES.index(stage) :]
        for name in later:
            self.provenance.pop(name, None)
            self.usage.pop(name, None)
            self.retried.pop(name, None)
        self.repairs = [r for r in self.repairs if r.stage not in later]
        if "decompose" in later:
            self.plan = self.task = None
        if "segment" in later:
            self.answered_times = self.video = self.segments = None
        for seg in self.segments or ():
            seg.paraphrases, seg.chosen = [], None
        self.task_paraphrases = []
        self.status, self.failed_stage, self.error = "pending", None, None


class LabelsError(TreadError, ValueError):
    pass


def journal_of(path: Path) -> Path:
    """The journal beside a labels file: labels.jsonl -> labels.journal.jsonl."""
    return path.with_name(f"{path.stem}.journal{path.suffix}")


def _parse(line: str | bytes, where: str) -> EpisodeLabels:
    try:
        return EpisodeLabels.model_validate_json(line)
    except ValidationError as e:
        raise LabelsError(first_problem(e, where)) from None


def _lines(path: Path) -> Iterator[tuple[int, bytes]]:
    """(byte offset, line) of every complete line; a last line without its newline (a write cut
    short by a kill) is left out."""
    if not path.exists():
        return
    with path.open("rb") as f:
        offset = 0
        for line in f:
            if not line.endswith(b"\n"):
                return
            if line.strip():
                yield offset, line
            offset += len(line)


def episode_lines(path: Path) -> Iterator[tuple[int, bytes]]:
    """(episode index, line) of a labels file's records, in file order, each line checked."""
    for n, (_, line) in enumerate(_lines(path), start=1):
        yield _parse(line, f"{path}:{n}").episode_index, line


def read_labels(path: Path) -> dict[int, EpisodeLabels]:
    """Every record of a labels file, with what its journal (a run in progress, or killed) added since."""
    records: dict[int, EpisodeLabels] = {}
    for source in (path, journal_of(path)):
        for n, (_, line) in enumerate(_lines(source), start=1):
            rec = _parse(line, f"{source}:{n}")
            records[rec.episode_index] = rec
    return records


class LabelStore:
    """A run's labels (labels.jsonl and its journal), for the process holding the output folder's
    lock. Memory holds an offset per episode, not the records: `get` reads one when it is needed."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.journal = journal_of(path)
        self._offsets: dict[int, int] = {}  # episode -> offset of its line in labels.jsonl
        self._appending: IO[bytes] | None = None

    def open(self) -> LabelStore:
        """Compact what an earlier run left in the journal, then index labels.jsonl."""
        self.compact()
        self._offsets = {}
        for n, (offset, line) in enumerate(_lines(self.path), start=1):
            self._offsets[_parse(line, f"{self.path}:{n}").episode_index] = offset
        return self

    def get(self, episode: int) -> EpisodeLabels | None:
        """The episode's record as labels.jsonl held it when the store was opened."""
        offset = self._offsets.get(episode)
        if offset is None:
            return None
        with self.path.open("rb") as f:
            f.seek(offset)
            return _parse(f.readline(), f"{self.path}: episode {episode}")

    def append(self, record: EpisodeLabels) -> None:
        """The episode's record after a stage, appended to the journal and flushed (a SIGKILL keeps it)."""
        if self._appending is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._appending = self.journal.open("ab")
        self._appending.write(record.model_dump_json().encode() + b"\n")
        self._appending.flush()

    def compact(self) -> None:
        """labels.jsonl with the journal's last record of each episode put in, in episode order, then
        the journal removed. Streams both files: memory holds an offset per journalled episode."""
        self.close()
        latest: dict[int, int] = {}  # episode -> offset of its last record in the journal
        for n, (offset, line) in enumerate(_lines(self.journal), start=1):
            latest[_parse(line, f"{self.journal}:{n}").episode_index] = offset
        if not latest:
            self.journal.unlink(missing_ok=True)
            return
        with self.journal.open("rb") as journal, atomic_writer(self.path, "wb") as out:
            pending = iter(sorted(latest))
            nxt = next(pending, None)

            def journalled(episode: int) -> bytes:
                journal.seek(latest[episode])
                return journal.readline()

            for episode, line in episode_lines(self.path):
                while nxt is not None and nxt < episode:
                    out.write(journalled(nxt))
                    nxt = next(pending, None)
                if nxt == episode:
                    out.write(journalled(nxt))
                    nxt = next(pending, None)
                else:
                    out.write(line)
            while nxt is not None:
                out.write(journalled(nxt))
                nxt = next(pending, None)
        self.journal.unlink()

    def records(self) -> Iterator[EpisodeLabels]:
        """Every record of labels.jsonl, in episode order (compact first to include the journal)."""
        for n, (_, line) in enumerate(_lines(self.path), start=1):
            yield _parse(line, f"{self.path}:{n}")

    def close(self) -> None:
        if self._appending is not None:
            self._appending.close()
            self._appending = None


def write_labels(path: Path, records: Iterable[EpisodeLabels] | dict[int, EpisodeLabels]) -> None:
    """A labels file of these records, in episode order (no journal: for files made whole)."""
    ordered = sorted(records.values() if isinstance(records, dict) else records, key=lambda r: r.episode_index)
    write_atomic(path, "".join(rec.model_dump_json() + "\n" for rec in ordered))
    journal_of(path).unlink(missing_ok=True)
