"""Session-wide fixtures (the tiny model and the sample dataset are built once per test session), the vLLM tests'
xdist group, and what the test files share: stand-in backends, a run of some of the sample episodes, damage to a
dataset, checks of a command's error, of generated Python and of a v2.1 copy read by lerobot 0.3.3."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import types
from concurrent.futures import Future
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tread_local.backends.base import Backend, answered
from tread_local.backends.dryrun import answer_text
from tread_local.query import Answer, Request

ROOT = Path(__file__).resolve().parents[1]

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # tests must never reach a hub
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(scope="session")
def tread_home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A private TREAD_HOME, so the tiny card's weights path points into this session's temp folder."""
    home = tmp_path_factory.mktemp("tread_home")
    mp = pytest.MonkeyPatch()
    mp.setenv("TREAD_HOME", str(home))
    yield home
    mp.undo()


@pytest.fixture(scope="session")
def tiny_model(tread_home: Path) -> Path:
    from tread_local.cards import load_card
    from tread_local.tiny import build_tiny

    return build_tiny(Path(load_card("tiny-qwen2.5-vl").weights_path()))


@pytest.fixture(scope="session")
def tiny_qwen3_vl(tread_home: Path) -> Path:
    """The tiny Qwen3-VL, in the tiny-qwen3-vl card's weights folder."""
    from tread_local.cards import load_card
    from tread_local.tiny import build_tiny

    return build_tiny(Path(load_card("tiny-qwen3-vl").weights_path()), card="tiny-qwen3-vl")


@pytest.fixture(scope="session")
def sample_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tread_local.sample_data import generate_sample_dataset

    return generate_sample_dataset(tmp_path_factory.mktemp("sample") / "sample", episodes=4, seed=0)


@pytest.fixture(scope="module")
def one_torch_thread():
    """Training modules on 2 shared cores: one torch thread contends least (restored afterwards)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# vLLM on this CPU: eager mode, the worker in the server process; its KV cache is the card's
# (cpu_kv_cache_gib), as a user's is: no VLLM_* variable is set.
VLLM_TEST_ARGS = ["--enforce-eager", "--distributed-executor-backend", "uni"]
# The pytest-xdist group of every test that starts vLLM (pyproject.toml runs two workers): they run one after
# another on one worker, and no two vLLM engines (each binds its threads to the first core) share the CPU.
VLLM_GROUP = "vllm"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Each test without a group is in its file's: a file runs whole on one worker. The vLLM group goes first, so
    the longest chain of tests starts at once and the other worker takes the files meanwhile."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
    items.sort(key=lambda item: item.get_closest_marker("xdist_group").args[0] != VLLM_GROUP)  # stable


class CountingBackend(Backend):
    """Wraps a real backend and records every request it is asked to answer."""

    def __init__(self, inner: Backend) -> None:
        self.inner, self.requests = inner, []
        self.capacity = inner.capacity

    def submit(self, request: Request) -> Future[Answer]:
        self.requests.append(request)
        return self.inner.submit(request)

    def close(self) -> None:
        self.inner.close()


class SchemaAnswers(Backend):
    """Answers every request at once with the dry run's answer (a simple one its JSON schema allows,
    tread_local/backends/dryrun.py): for tests about data and runs, not about a model."""

    def __init__(self) -> None:
        self.requests: list[Request] = []

    def submit(self, request: Request) -> Future[Answer]:
        self.requests.append(request)
        return answered(Answer(request.id, answer_text(request), 1, 1, 0.0))


# A run of the 4 sample episodes that relabels two of them, episodes 1 and 3 (not the first ones), chosen by
# `episodes` or by the paper's `select` (patterns leaving out "put ..." and "push ...", episodes 0 and 2).
SUBSET = [1, 3]
SUBSET_SELECTIONS = {"episodes": {"episodes": SUBSET}, "select": {"select": {"exclude": ["^put", "^push"]}}}


def relabel_subset(dataset: Path, out: Path, how: str = "episodes"):
    """Relabel SUBSET of the sample `dataset` into `out`, chosen as SUBSET_SELECTIONS[how] says, with SchemaAnswers;
    the run's config."""
    from tread_local.config import load_config
    from tread_local.executors import relabel
    from tread_local.executors.plan import lend

    cfg = load_config(None, {"dataset": str(dataset), "output": str(out), **SUBSET_SELECTIONS[how]})
    assert relabel(cfg, make_backend=lend(SchemaAnswers())).failed == 0
    return cfg


SHIFT_S = 0.2  # the oracle's every inner boundary is this late


class ShiftedTruth(Backend):
    """Answers with the ground truth's plan, its boundaries SHIFT_S late, and paraphrases made by
    rewording the label: a stand-in VLM whose errors are known."""

    def __init__(self, dataset: Path) -> None:
        from tread_local.eval.ground_truth import load_ground_truth

        self.truth = load_ground_truth(dataset)

    def _text(self, request: Request) -> str:
        stage, episode, i = request.id.split("/")[:3]
        gt = self.truth[int(episode)]
        if stage == "decompose":
            return json.dumps({"subtasks": gt.plan})
        if stage == "segment":
            end = gt.segments[-1].end_s
            late = [0.0, *(round(s.start_s + SHIFT_S, 6) for s in gt.segments[1:]), end]
            return json.dumps(
                {
                    f"subtask_{k + 1}": {"subtask": s.label, "start": late[k], "end": late[k + 1]}
                    for k, s in enumerate(gt.segments)
                }
            )
        label = gt.segments[int(i)].label
        return json.dumps({"paraphrases": [f"now {label}", f"{label} carefully", f"please {label} slowly"]})

    def submit(self, request):
        return answered(Answer(request.id, self._text(request), 1, 1, 0.0))


def _set_episode_column(root: Path, name: str, values: list) -> None:
    """Overwrite column `name` of a LeRobot v3.0 dataset's episode metadata with `values` (to damage it)."""
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    column = table.schema.get_field_index(name)
    pq.write_table(table.set_column(column, name, pa.array(values, table.schema.field(name).type)), path)


def reencode_video(path: Path) -> None:
    """Re-encode an mp4 in place as another render of the same episode would be: as many frames at the same
    times, other pixels (inverted), h264 at another quality; its length, fps and task are unchanged."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        rate = stream.average_rate
        frames = [255 - frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=rate, options={"g": "2", "crf": "20"})
        stream.height, stream.width, stream.pix_fmt = *frames[0].shape[:2], "yuv420p"
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts, frame.time_base = i, 1 / rate
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


def one_line_error(result) -> str:
    """The one `error:` line of a command that failed on bad input (exit 2): its last line, no traceback."""
    assert result.exit_code == 2, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and result.output.rstrip().endswith(errors[0]), result.output  # one line, no traceback
    return errors[0]


def ruff_problems(path: Path) -> str:
    """What `ruff check` and `ruff format --check`, with the project's settings, find wrong with the file at `path`
    (anywhere: pyproject.toml is given); "" when both pass."""
    config = ["--config", str(ROOT / "pyproject.toml")]
    found = []
    for args in (["check", "--output-format", "concise", "--no-cache"], ["format", "--check", "--diff", "--no-cache"]):
        result = subprocess.run(
            [sys.executable, "-m", "ruff", *args, *config, str(path)], capture_output=True, text=True
        )
        if result.returncode != 0:
            found.append(f"ruff {args[0]}:\n{result.stdout}{result.stderr}")
    return "\n".join(found)


READER = Path(__file__).parent / "lerobot_scripts" / "lerobot_v21_reader.py"
HORIZON = 10  # pi0_fast_libero's action_horizon: the delta_timestamps openpi asks for


def read_v21(home: Path, repo_ids: list[str], tmp: Path) -> list[tuple[dict, dict[str, np.ndarray]]]:
    """What lerobot 0.3.3 returns for each $HF_LEROBOT_HOME/<repo_id>, as openpi asks for it (one subprocess)."""
    from tread_local.testing.source_writers import V21_DIR

    if not (V21_DIR / "lerobot-0.3.3.dist-info").is_dir():
        pytest.fail(f"{V21_DIR}: no lerobot 0.3.3 (run scripts/setup.sh)")
    outs = [tmp / f"read_{n}.npz" for n in range(len(repo_ids))]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(V21_DIR), *filter(None, [os.environ.get("PYTHONPATH")])]),
        "HF_LEROBOT_HOME": str(home),
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_CACHE": str(tmp / "hf_datasets"),
    }
    args = [str(HORIZON)] + [str(x) for pair in zip(repo_ids, outs, strict=True) for x in pair]
    proc = subprocess.run(
        [sys.executable, str(READER), *args], check=False, env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    reads = []
    for out in outs:
        z = np.load(out)
        info = json.loads(str(z["info"]))
        assert info["codebase_version"] == "v2.1" and Path(info["lerobot_file"]).is_relative_to(
            V21_DIR
        )  # not the venv's 0.4.4
        reads.append((info, {k: z[k] for k in z.files if k != "info"}))
    return reads


def _openpi_stubs() -> dict[str, object]:
    """Stand-ins for the names of openpi's config.py with the fields the block may use (openpi itself
    needs JAX and cannot be installed here); enough to run the block and its create()."""

    @dataclasses.dataclass(frozen=True)
    class DataConfig:  # training/config.py: the fields the block and create_base_config touch
        repo_id: str | None = None
        repack_transforms: object = None
        data_transforms: object = None
        model_transforms: object = None
        action_sequence_keys: tuple = ("actions",)
        prompt_from_task: bool = False

    @dataclasses.dataclass(frozen=True)
    class DataConfigFactory:
        repo_id: str = "MISSING"
        base_config: DataConfig | None = None

        def create_base_config(self, assets_dirs, model_config):
            return dataclasses.replace(self.base_config or DataConfig(), repo_id=self.repo_id)

    def model(kind):
        return lambda **kw: types.SimpleNamespace(kind=kind, model_type=kind.upper(), kw=kw)

    ns = types.SimpleNamespace
    return {
        "dataclasses": dataclasses, "pathlib": pathlib, "override": lambda f: f,
        "_model": ns(BaseModelConfig=object),
        "_transforms": ns(Group=lambda inputs=(), outputs=(): ("group", tuple(inputs), tuple(outputs)),
                          RepackTransform=lambda structure: ("repack", structure)),
        "libero_policy": ns(LiberoInputs=lambda model_type: ("LiberoInputs", model_type),
                            LiberoOutputs=lambda: "LiberoOutputs"),
        "pi0_fast": ns(Pi0FASTConfig=model("pi0_fast")), "pi0_config": ns(Pi0Config=model("pi0")),
        "weight_loaders": ns(CheckpointWeightLoader=lambda params_path: ("weights", params_path)),
        "_optimizer": ns(CosineDecaySchedule=lambda **kw: kw),
        "DataConfig": DataConfig, "DataConfigFactory": DataConfigFactory,
        "ModelTransformFactory": lambda: (lambda model_config: ("model_transforms", model_config.kind)),
        "TrainConfig": lambda **kw: ns(**kw), "_CONFIGS": [], "_CONFIGS_DICT": {},
    }  # fmt: skip
