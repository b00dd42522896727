"""The GPU check (run by scripts/device_check.sh, by hand, on a machine with a CUDA torch; never by the tests).

1. The tiny model end to end on the GPU through the transformers backend: the sample dataset is
   relabelled by the real runner (three stages, grammar-constrained decoding, validation, exports)
   with the tiny card in bfloat16 on `--device`.
2. The grammar stress set: every answer schema at the largest settings a run allows (16 sub-tasks,
   a 60 s grid at 0.1 s, 10 paraphrases), each answered greedily and sampled, and validated by the
   pydantic model it was generated from.
Prints episodes/s and how many answers were valid; exit code 1 when an answer was invalid or an
episode failed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import yaml


def _environment(device: str) -> None:
    import torch
    import transformers

    print(
        f"python {sys.version.split()[0]}, torch {torch.__version__} (CUDA {torch.version.cuda}), transformers "
        f"{transformers.__version__}"
    )
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            sys.exit(f"device_check: --device {device}, but torch sees no GPU (torch.cuda.is_available() is False)")
        props = torch.cuda.get_device_properties(torch.device(device))
        print(
            f"GPU: {props.name}, {props.total_memory / 2**30:.1f} GiB, compute capability {props.major}.{props.minor}"
        )


def _card(work: Path, dtype: str) -> Path:
    """The tiny card in `dtype`, its weights built in `work` (offline, seconds)."""
    from tread_local.cards import TINY_CARD, load_card
    from tread_local.tiny import build_tiny

    card = load_card(TINY_CARD)
    weights = build_tiny(work / "tiny-qwen2.5-vl")
    path = work / "tiny-device.yaml"
    data = card.model_dump(mode="json") | {"name": "tiny-device", "weights": str(weights), "dtype": dtype}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def relabel(work: Path, card: Path, device: str, episodes: int, batch_size: int) -> bool:
    from tread_local.cli import app
    from tread_local.sample_data import generate_sample_dataset

    dataset = work / "sample"
    if not (dataset / "meta" / "info.json").exists():
        generate_sample_dataset(dataset, episodes=episodes)
    args = [
        "relabel",
        "--dataset",
        str(dataset),
        "--set",
        f"model.card={card}",
        "--set",
        "backend.name=transformers",
        "--set",
        f"backend.options.device={device}",
        "--set",
        f"backend.options.batch_size={batch_size}",
    ]
    code = app(args, standalone_mode=False)
    if code:
        print(f"device_check: tread relabel exited with {code}")
        return False
    summary = json.loads((work / "sample.tread" / "summary.json").read_text())
    (worker,) = summary["throughput"]["workers"]
    requests = sum(stage["sent"] for stage in worker["stages"].values())
    rejected = sum(summary["retried"].values())  # episodes whose first answer a stage rejected
    print(
        f"relabel: {summary['done']}/{summary['episodes']} episodes done, {summary['failed']} failed; "
        f"{requests} answers sent, {rejected} rejected once and asked again; "
        f"{worker['episodes_per_s']:.2f} episodes/s, {worker['tokens_per_s']:.0f} tokens/s "
        f"(engine load {worker['load_seconds']:.1f} s, batch size {batch_size})"
    )
    return summary["failed"] == 0


def grammar_stress(card_path: Path, device: str) -> bool:
    from tread_local.backends.hf import TransformersBackend
    from tread_local.backends.options import TransformersOptions
    from tread_local.budget import WORST_LABEL
    from tread_local.cards import load_card
    from tread_local.query import Message, Request, SamplingSettings
    from tread_local.schemas import (
        json_schema,
        paraphrases_model,
        plan_model,
        segmentation_model,
        segmentation_schema,
    )

    plan = [f"{WORST_LABEL[:70]} {i:02d}" for i in range(16)]
    cases = {
        "plan, 16 sub-tasks": (plan_model(16), json_schema(plan_model(16)), None),
        "segmentation, 16 sub-tasks, 60 s at 0.1 s": (
            segmentation_model(16, 60.0, 0.1),
            segmentation_schema(plan, 60.0, 0.1),
            {"plan": plan},
        ),
        "paraphrases, k=10": (paraphrases_model(10), json_schema(paraphrases_model(10)), None),
    }
    backend = TransformersBackend(load_card(str(card_path)), TransformersOptions(device=device))
    valid = total = 0
    try:
        for name, (model, schema, context) in cases.items():
            for sampling in (
                SamplingSettings(max_tokens=4096),
                SamplingSettings(temperature=1.0, max_tokens=4096, seed=1),
            ):
                request = Request(
                    f"stress/{total}", (Message("user", (f"Answer with JSON: {name}.",)),), schema, sampling
                )
                started = time.perf_counter()
                (answer,) = backend.generate([request])
                total += 1
                try:
                    model.model_validate_json(answer.text, context=context)
                    valid += 1
                    verdict = "valid"
                except ValueError as e:
                    verdict = f"INVALID ({str(e).splitlines()[0]}; answer {answer.text[:120]!r}, error {answer.error})"
                print(
                    f"  {name}, temperature {sampling.temperature:g}: {answer.completion_tokens} tokens in "
                    f"{time.perf_counter() - started:.1f} s, {verdict}"
                )
    finally:
        backend.close()
    print(f"grammar stress set: {valid}/{total} answers valid")
    return valid == total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float16", "float32"))
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument(
        "--work", type=Path, default=Path("device-check"), help="Folder for the model, data and results."
    )
    args = parser.parse_args()
    _environment(args.device)
    args.work.mkdir(parents=True, exist_ok=True)
    card = _card(args.work.resolve(), args.dtype)
    ok = relabel(args.work.resolve(), card, args.device, args.episodes, args.batch_size)
    ok = grammar_stress(card, args.device) and ok
    sys.exit(0 if ok else 1)


if __name__ == "__main__":  # the runner's preparation workers start from a forkserver
    main()
