"""LoRA fine-tuning on the tiny model: the examples are what inference sends, training learns,
the adapter round-trips and changes the transformers backend, bad input fails before training."""

from __future__ import annotations

import json
import shutil
from concurrent.futures import Future
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import VLLM_GROUP
from safetensors import safe_open
from typer.testing import CliRunner

from tread_local.backends.base import Backend, BackendError, answered
from tread_local.backends.hf import TransformersBackend
from tread_local.backends.qwen_inputs import conversation
from tread_local.backends.registry import create_backend
from tread_local.cache import model_identity
from tread_local.cards import load_card
from tread_local.cli import app
from tread_local.config import load_config
from tread_local.engine import engine_spec
from tread_local.errors import ConfigError
from tread_local.executors import relabel
from tread_local.executors.plan import lend
from tread_local.finetune.data import (
    IGNORE,
    FinetuneDataError,
    collate,
    ground_truth_labels,
    labels_examples,
)
from tread_local.finetune.train import (
    ADAPTER_DIR,
    METRICS_FILE,
    MODEL_DIR,
    evaluate,
    load_finetune_config,
    load_model,
    merge,
    prepare,
    train,
)
from tread_local.labels import read_labels, write_labels
from tread_local.query import Answer, Request

SMOKE = Path(__file__).resolve().parents[2] / "finetune" / "tiny-smoke.yaml"
CARD = "tiny-qwen2.5-vl"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def labels(sample_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A reviewed labels.jsonl of the sample dataset: its ground truth, every episode done."""
    path = tmp_path_factory.mktemp("ft") / "sample.tread" / "labels.jsonl"
    write_labels(path, ground_truth_labels(sample_dataset))
    return path


def smoke(sample_dataset: Path, **overrides: object):
    return load_finetune_config(SMOKE, {"data.dataset": str(sample_dataset), **overrides})


class Replay(Backend):
    """Answers each request with the text stored for its id; records the requests."""

    def __init__(self, answers: dict[str, str]) -> None:
        self.answers, self.requests = answers, []

    def submit(self, request: Request) -> Future[Answer]:
        self.requests.append(request)
        return answered(Answer(request.id, self.answers[request.id], 1, 1, 0.0))


def same_request(a: Request, b: Request) -> bool:
    ca, cb = conversation(a), conversation(b)
    return (
        ca.messages == cb.messages
        and a.schema == b.schema
        and len(ca.images) == len(cb.images)
        and all(np.array_equal(x, y) for x, y in zip(ca.images, cb.images, strict=True))
        and len(ca.videos) == len(cb.videos)
        and all(
            np.array_equal(x.frames, y.frames) and x.frame_indices == y.frame_indices and x.fps == y.fps
            for x, y in zip(ca.videos, cb.videos, strict=True)
        )
    )


def test_examples_are_the_runs_requests_and_answers_it_accepts(tiny_model, sample_dataset, labels, tmp_path):
    """A real run, answered with the examples' answers, sends exactly the examples' requests and
    ends with the labels the examples were made from."""
    card = load_card(CARD)
    run = load_config(None, {"dataset": str(sample_dataset), "output": str(tmp_path / "out")})
    examples = labels_examples(labels, run, card).examples
    assert examples and {e.stage for e in examples} == {"decompose", "segment", "diversify"}
    backend = Replay({e.id: e.answer for e in examples})
    relabel(run, make_backend=lend(backend), export=False)
    assert sorted(r.id for r in backend.requests) == sorted(e.id for e in examples)
    by_id = {e.id: e.request for e in examples}
    assert all(same_request(r, by_id[r.id]) for r in backend.requests)
    assert '"adapter"' not in (tmp_path / "out" / "labels.jsonl").read_text()  # runs without one: bytes as before
    got, want = read_labels(tmp_path / "out" / "labels.jsonl"), read_labels(labels)
    assert set(got) == set(want)
    for i, rec in got.items():
        assert rec.status == "done" and rec.plan == want[i].plan and not rec.repairs
        assert [(s.label, s.start_frame, s.end_frame, s.paraphrases) for s in rec.segments] == [
            (s.label, s.start_frame, s.end_frame, s.paraphrases) for s in want[i].segments
        ]


@pytest.fixture(scope="module")
def engine(tiny_model):
    """The transformers backend on the tiny card, without an adapter."""
    return TransformersBackend(load_card(CARD))


def test_loss_only_on_answer_tokens_after_the_prompt_inference_sends(engine, sample_dataset, labels):
    data = prepare(smoke(sample_dataset, **{"data.eval_fraction": 0.0}), labels)
    tokenizer = data.processor.tokenizer
    by_id = {e.id: e for e in data.examples.examples}
    for enc in [next(e for e in data.train if e.id.startswith(s)) for s in ("decompose", "segment", "diversify")]:
        sent = engine._inputs([by_id[enc.id].request])  # what the transformers engine feeds the model
        n = enc.prompt_tokens
        assert n == sent["input_ids"].shape[1]
        assert torch.equal(enc.inputs["input_ids"][:, :n], sent["input_ids"])
        for key in ("pixel_values", "pixel_values_videos", "image_grid_thw", "video_grid_thw"):
            assert (key in sent) == (key in enc.inputs)
            if key in sent:
                assert torch.equal(enc.inputs[key], sent[key])
        assert (enc.labels[0, :n] == IGNORE).all()
        answer = enc.labels[0, n:].tolist()
        assert answer == enc.inputs["input_ids"][0, n:].tolist()
        assert tokenizer.decode(answer) == by_id[enc.id].answer + "<|im_end|>"
    batch = collate(data.train[:3], tokenizer.pad_token_id)
    padded = batch["attention_mask"] == 0
    assert padded.any() and (batch["labels"][padded] == IGNORE).all()
    assert (batch["labels"] != IGNORE).sum() == sum((e.labels != IGNORE).sum() for e in data.train[:3])


@pytest.fixture(scope="module")
def trained(tiny_model, sample_dataset, labels, tmp_path_factory):
    """A few LoRA steps on one fixed batch (every train example of stages 1 and 3), lr high enough to move."""
    cfg = smoke(
        sample_dataset,
        **{
            "data.stages": ["decompose", "diversify"],
            "data.eval_fraction": 0.25,
            "train.batch_size": 64,
            "train.steps": 4,
            "train.lr": 1e-2,
            "train.eval_every": 4,
            "train.save_every": 2,
        },
    )
    out = tmp_path_factory.mktemp("ft_out")
    return cfg, train(cfg, labels, out)


def test_lora_steps_reduce_training_loss_on_a_fixed_batch(trained):
    cfg, result = trained
    losses = [m["loss"] for m in result.metrics if "loss" in m]
    assert len(losses) == cfg.train.steps
    assert losses[-1] < losses[0] - 0.05, losses  # the loss at step 1 is the base model's (LoRA B starts at 0)
    evals = [m for m in result.metrics if "eval_loss" in m]
    assert [m["step"] for m in evals] == [0, 4] and result.eval_examples > 0
    lines = (result.output_dir / METRICS_FILE).read_text().splitlines()
    assert len(lines) == len(result.metrics)
    assert (result.output_dir / "checkpoint-2" / "adapter_model.safetensors").is_file()


def test_adapter_is_only_on_the_language_model(trained):
    _, result = trained
    with safe_open(str(result.adapter / "adapter_model.safetensors"), "pt") as f:
        keys = list(f.keys())
    assert keys and all(".language_model." in k for k in keys)
    assert any("q_proj" in k for k in keys) and any("down_proj" in k for k in keys)


def _logits(model, inputs) -> torch.Tensor:
    with torch.no_grad():
        return model(**inputs).logits


@pytest.fixture(scope="module")
def probe(sample_dataset, labels):
    """One stage-3 request and its model inputs as the transformers engine builds them."""
    run = load_config(None, {"dataset": str(sample_dataset)})
    return next(e.request for e in labels_examples(labels, run, load_card(CARD), ["diversify"]).examples)


def test_saved_adapter_reloads_with_equal_logits(trained, probe, engine):
    from peft import PeftModel

    _, result = trained
    inputs = engine._inputs([probe])
    reloaded = PeftModel.from_pretrained(load_model(load_card(CARD), "float32", "cpu"), str(result.adapter)).eval()
    torch.testing.assert_close(_logits(reloaded, inputs), _logits(result.model, inputs), atol=1e-5, rtol=1e-5)
    base = _logits(engine._model, inputs)
    assert (base - _logits(reloaded, inputs)).abs().max() > 1e-3


def test_transformers_backend_with_the_adapter(trained, probe, engine, sample_dataset, tmp_path):
    _, result = trained
    plain = engine
    card = load_card(CARD).model_copy(update={"adapter": str(result.adapter)})
    adapted = TransformersBackend(card)
    inputs = plain._inputs([probe])
    with_adapter, without = _logits(adapted._model, inputs), _logits(plain._model, inputs)
    assert (with_adapter - without).abs().max() > 1e-3
    torch.testing.assert_close(with_adapter, _logits(result.model, inputs), atol=1e-4, rtol=1e-4)  # merged in memory
    answer = adapted.generate([probe])[0]
    assert answer.error is None and answer.text.startswith('{"paraphrases":[')
    # A run config names it; the request cache tells the two models apart; vLLM refuses it for now.
    run = load_config(None, {"dataset": str(sample_dataset), "model": {"adapter": str(result.adapter)}})
    assert engine_spec(run).card.adapter == str(result.adapter)
    assert model_identity(engine_spec(run).card) != model_identity(load_card(CARD))
    # The merged checkpoint loads in the transformers backend and answers like the adapter.
    merged = merge(result.adapter, tmp_path / "merged", load_card(CARD))
    from_merged = TransformersBackend(load_card(CARD).model_copy(update={"weights": str(merged)}))
    torch.testing.assert_close(_logits(from_merged._model, inputs), with_adapter, atol=1e-4, rtol=1e-4)


def test_bad_input_fails_before_training(tiny_model, sample_dataset, labels, tmp_path):
    records = read_labels(labels)
    for rec in records.values():
        rec.status = "pending"
    pending = tmp_path / "pending.tread" / "labels.jsonl"
    write_labels(pending, records)
    out = tmp_path / "out"
    with pytest.raises(FinetuneDataError, match="no done episodes"):
        train(smoke(sample_dataset), pending, out)
    assert not out.exists()  # nothing was written, no model loaded
    no_media = tmp_path / "no_media"
    shutil.copytree(sample_dataset, no_media)
    next(no_media.glob("videos/*/chunk-000/file-000.mp4")).unlink()
    with pytest.raises(FinetuneDataError, match="video file missing"):
        train(smoke(no_media), labels, out)
    with pytest.raises(FinetuneDataError, match="labels file not found"):
        train(smoke(sample_dataset), tmp_path / "nothing.jsonl", out)
    one = tmp_path / "one.tread" / "labels.jsonl"
    write_labels(one, {0: records[0].model_copy(update={"status": "done"})})
    with pytest.raises(FinetuneDataError, match="cannot be split"):
        train(smoke(sample_dataset), one, out)
    assert not out.exists()
    result = CliRunner().invoke(
        app,
        [
            "finetune",
            "train",
            "--config",
            str(SMOKE),
            "--labels",
            str(pending),
            "--set",
            f"data.dataset={sample_dataset}",
            "--output",
            str(out),
        ],
    )
    assert result.exit_code == 2 and "no done episodes" in result.output, result.output
    result = CliRunner().invoke(
        app, ["finetune", "train", "--config", str(SMOKE), "--labels", str(labels), "--set", "lora.r=0"]
    )
    assert result.exit_code == 2 and "lora.r" in result.output, result.output
    result = CliRunner().invoke(
        app, ["finetune", "merge", str(tmp_path / "no-adapter"), "-o", str(tmp_path / "merged"), "--card", CARD]
    )
    assert result.exit_code == 2 and "no LoRA adapter" in result.output and not (tmp_path / "merged").exists(), (
        result.output
    )


def test_eval_loss_is_token_weighted_over_held_out_examples(trained, sample_dataset, labels):
    cfg, result = trained
    data = prepare(cfg, labels)
    assert {e.episode for e in data.train}.isdisjoint({e.episode for e in data.eval})
    final = next(m["eval_loss"] for m in reversed(result.metrics) if "eval_loss" in m)
    assert evaluate(result.model, data.eval, 1, data.processor.tokenizer.pad_token_id, "cpu") == pytest.approx(
        final, rel=1e-4
    )


def _tensors(folder: Path) -> dict[str, torch.Tensor]:
    with safe_open(str(folder / "adapter_model.safetensors"), "pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open is not a dict: no __iter__


def test_a_run_killed_after_a_checkpoint_resumes_to_the_same_adapter(trained, labels, tmp_path):
    cfg, result = trained
    out = tmp_path / "killed"
    shutil.copytree(result.output_dir, out)
    shutil.rmtree(out / ADAPTER_DIR)  # killed after checkpoint-2, metrics.jsonl already longer
    with pytest.raises(ConfigError, match="--resume"):
        train(cfg, labels, out)
    changed = cfg.model_copy(update={"train": cfg.train.model_copy(update={"lr": 1e-3})})
    with pytest.raises(ConfigError, match=r"only train\.steps"):
        train(changed, labels, out, resume=True)
    resumed = train(cfg, labels, out, resume=True)
    want, got = _tensors(result.adapter), _tensors(resumed.adapter)
    assert want.keys() == got.keys()
    for key in want:
        torch.testing.assert_close(got[key], want[key], atol=1e-6, rtol=1e-5)

    def losses(metrics):
        return [m["loss"] if "loss" in m else m["eval_loss"] for m in metrics]

    assert [m["step"] for m in resumed.metrics] == [m["step"] for m in result.metrics]
    assert losses(resumed.metrics) == pytest.approx(losses(result.metrics), rel=1e-5)


def test_labels_made_with_an_adapter_say_so(sample_dataset, labels, tmp_path):
    adapter = tmp_path / "some" / "adapter"
    run = load_config(
        None, {"dataset": str(sample_dataset), "output": str(tmp_path / "out"), "model": {"adapter": str(adapter)}}
    )
    examples = labels_examples(labels, run, load_card(CARD), ["decompose"]).examples
    relabel(run, make_backend=lend(Replay({e.id: e.answer for e in examples})), stages=("decompose",), export=False)
    records = read_labels(tmp_path / "out" / "labels.jsonl")
    assert records and all(r.provenance["decompose"].adapter == str(adapter) for r in records.values())


def test_labels_no_schema_valid_answer_can_say_are_skipped_with_the_reason(sample_dataset, labels, tmp_path):
    records = read_labels(labels)
    records[0].segments[1].paraphrases[0] = 'take the "red" block'  # quotes: outside the label pattern
    records[1].plan = ['grasp the "red" block', *records[1].plan[1:]]
    edited = tmp_path / "edited.tread" / "labels.jsonl"
    write_labels(edited, records)
    run = load_config(None, {"dataset": str(sample_dataset)})
    result = labels_examples(edited, run, load_card(CARD))
    why = dict(result.skipped)
    assert set(why) == {"diversify/0/1", "decompose/1/0"}
    assert "paraphrases" in why["diversify/0/1"] and "subtasks" in why["decompose/1/0"]
    assert len(result.examples) == len(labels_examples(labels, run, load_card(CARD)).examples) - 2


def test_a_segment_with_fewer_than_k_paraphrases_is_an_example_asking_for_what_it_holds(
    sample_dataset, labels, tmp_path
):
    """A run keeps k paraphrases less the duplicates its repair dropped: training takes the segment,
    asking for as many as it holds, so request, schema and answer agree."""
    records = read_labels(labels)
    records[0].segments[1].paraphrases = records[0].segments[1].paraphrases[:2]  # k is 3
    edited = tmp_path / "edited.tread" / "labels.jsonl"
    write_labels(edited, records)
    run = load_config(None, {"dataset": str(sample_dataset)})
    result = labels_examples(edited, run, load_card(CARD), ["diversify"])
    assert result.skipped == []
    two = next(e for e in result.examples if e.id == "diversify/0/1")
    three = next(e for e in result.examples if e.id == "diversify/0/0")
    assert json.loads(two.answer)["paraphrases"] == records[0].segments[1].paraphrases
    assert (
        two.request.schema["properties"]["paraphrases"]["maxItems"],
        three.request.schema["properties"]["paraphrases"]["maxItems"],
    ) == (2, 3)
    assert " 2 " in two.request.messages[-1].content[-1] and " 3 " in three.request.messages[-1].content[-1]


def test_full_fine_tuning_trains_the_language_model_and_loads_as_weights(
    tiny_model, sample_dataset, labels, probe, engine, tmp_path
):
    """train.method full (for a random base LoRA cannot reach): the language model's weights move,
    the vision tower's do not, and the saved checkpoint is a card's weights for the transformers backend."""
    cfg = smoke(
        sample_dataset,
        **{
            "data.stages": ["decompose"],
            "data.eval_fraction": 0.0,
            "train.method": "full",
            "train.batch_size": 64,
            "train.steps": 3,
            "train.lr": 1e-3,
            "train.save_every": None,
        },
    )
    result = train(cfg, labels, tmp_path / "full")
    losses = [m["loss"] for m in result.metrics if "loss" in m]
    assert losses[-1] < losses[0] - 0.05, losses
    assert result.adapter == tmp_path / "full" / MODEL_DIR and (result.adapter / "model.safetensors").is_file()
    base = load_model(load_card(CARD), "float32", "cpu").state_dict()
    trained = result.model.state_dict()
    assert (
        trained["model.language_model.layers.0.self_attn.q_proj.weight"]
        - base["model.language_model.layers.0.self_attn.q_proj.weight"]
    ).abs().max() > 1e-4
    assert all(torch.equal(trained[k], v) for k, v in base.items() if k.startswith("model.visual."))
    inputs = engine._inputs([probe])
    loaded = TransformersBackend(load_card(CARD).model_copy(update={"weights": str(result.adapter)}))
    torch.testing.assert_close(_logits(loaded._model, inputs), _logits(result.model, inputs), atol=1e-4, rtol=1e-4)


def _greedy(llm, prompt: dict, lora=None) -> tuple[list[int], list[float]]:
    """Eight unconstrained greedy tokens and their log-probabilities, straight from vllm.LLM."""
    from vllm import SamplingParams

    (out,) = llm.generate(
        [prompt], SamplingParams(temperature=0.0, max_tokens=8, logprobs=1), use_tqdm=False, lora_request=lora
    )
    completion = out.outputs[0]
    return list(completion.token_ids), [
        lp[t].logprob for t, lp in zip(completion.token_ids, completion.logprobs, strict=True)
    ]


@pytest.mark.xdist_group(VLLM_GROUP)
def test_vllm_engine_and_server_apply_the_adapter_like_the_merged_checkpoint(
    trained, probe, sample_dataset, labels, tmp_path
):
    """vLLM's LoRA support: the engine sends the card's adapter with every request (a LoRARequest),
    `tread serve` serves it by name (--lora-modules) and the openai backend asks for that name.
    Both answer as the merged checkpoint does in the vLLM engine, and not as the base model."""
    from conftest import VLLM_TEST_ARGS, free_port

    from tread_local.backends.openai_client import OpenAIClientBackend
    from tread_local.backends.options import OpenAIOptions, VllmOptions
    from tread_local.backends.vllm_engine import VllmBackend, lora_name
    from tread_local.backends.vllm_server import start_server

    _, result = trained
    run = load_config(None, {"dataset": str(sample_dataset)})
    requests = [probe, next(e.request for e in labels_examples(labels, run, load_card(CARD), ["decompose"]).examples)]
    adapted = load_card(CARD).model_copy(update={"adapter": str(result.adapter)})
    in_process = VllmOptions(separate_engine_process=False, enforce_eager=True, distributed_executor_backend="uni")

    engine = create_backend("vllm", adapted, in_process)
    try:
        prompt = engine._prompt(probe)
        base, with_lora = _greedy(engine._llm, prompt), _greedy(engine._llm, prompt, engine._lora)
        answers = [a.text for a in engine.generate(requests)]
    finally:
        engine.close()
    assert all(a.startswith("{") for a in answers), answers
    merged = merge(result.adapter, tmp_path / "merged", load_card(CARD))
    engine = VllmBackend(load_card(CARD).model_copy(update={"weights": str(merged)}), in_process)
    try:
        from_merged = _greedy(engine._llm, engine._prompt(probe))
        assert [a.text for a in engine.generate(requests)] == answers
    finally:
        engine.close()
    assert with_lora[0] == from_merged[0]
    np.testing.assert_allclose(with_lora[1], from_merged[1], atol=1e-3)
    assert base != with_lora  # the adapter changes the model's next-token distribution

    server = start_server(adapted, port=free_port(), extra_args=VLLM_TEST_ARGS, log=tmp_path / "server.log")
    try:
        client = OpenAIClientBackend(adapted, OpenAIOptions(url=server.url))
        assert client.model == lora_name(adapted)
        assert [a.text for a in client.generate(requests)] == answers
        with pytest.raises(BackendError, match="--adapter"):  # a server without this adapter is refused
            OpenAIClientBackend(
                adapted.model_copy(update={"adapter": str(tmp_path / "another-adapter")}), OpenAIOptions(url=server.url)
            )
    finally:
        server.stop()


def test_two_processes_train_as_one_process_with_twice_the_accumulation(tiny_model, sample_dataset, labels, tmp_path):
    """Data parallel through accelerate (two CPU processes under torchrun, gloo): each step's
    gradients are averaged over both processes' micro-batches, so the losses, the eval loss and
    the adapter are those of one process accumulating both; only the main process writes."""
    import json
    import subprocess
    import sys

    from conftest import free_port

    sets = {
        "data.stages": ["decompose", "diversify"],
        "train.steps": 2,
        "train.batch_size": 2,
        "train.lr": 1e-2,
        "train.eval_every": 2,
        "train.save_every": None,
    }
    one = train(smoke(sample_dataset, **sets, **{"train.grad_accum": 2}), labels, tmp_path / "one")
    tread = Path(sys.executable).with_name("tread")
    argv = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        str(free_port()),
        str(tread),
        "finetune",
        "train",
        "--config",
        str(SMOKE),
        "--labels",
        str(labels),
        "--output",
        str(tmp_path / "two"),
        "--set",
        f"data.dataset={sample_dataset}",
        "--set",
        "train.grad_accum=1",
        *[a for k, v in sets.items() for a in ("--set", f"{k}={json.dumps(v)}")],
    ]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    said = done.stdout + done.stderr
    assert "2 processes" in said and said.count("adapter: ") == 1, said[-3000:]
    two = [json.loads(line) for line in (tmp_path / "two" / METRICS_FILE).read_text().splitlines()]
    assert len(two) == len(one.metrics)
    for a, b in zip(one.metrics, two, strict=True):
        assert {k: pytest.approx(v, rel=1e-4) for k, v in a.items() if k not in ("seconds", "grad_norm")} == {
            k: v for k, v in b.items() if k not in ("seconds", "grad_norm")
        }
    both = _tensors(one.adapter), _tensors(tmp_path / "two" / ADAPTER_DIR)
    assert both[0].keys() == both[1].keys()
    for key, value in both[0].items():
        torch.testing.assert_close(both[1][key], value, atol=1e-5, rtol=1e-4)
