# LoRA on a real Qwen2.5-VL on one GPU (bf16). Vision tower frozen; adapters on every linear layer
# of the language model. Set model.card to the card the labels were made with (its pixel budgets
# and video fps render the training examples, so training sees what inference sees).
# tread finetune train --config finetune/lora.yaml --labels <dataset>.tread/labels.jsonl
model:
  card: qwen2.5-vl-7b-instruct
data:
  run_config: null      # the relabel run's YAML, for its stage settings (few-shot set, k, camera); null: defaults
  captions: null        # a captions JSONL ({"media", "frames", "text"} per line; docs/finetune-vlm.md), with or instead of --labels
  stages: [decompose, segment, diversify]
  eval_fraction: 0.1
lora:
  r: 16
  alpha: 32
  dropout: 0.05
  target_modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]
  train_vision: false
train:
  steps: 1000
  batch_size: 1         # stage-2 prompts hold four videos; accumulate instead
  grad_accum: 16
  lr: 1.0e-4
  warmup_steps: 30
  schedule: cosine
  weight_decay: 0.0
  max_grad_norm: 1.0
  dtype: bfloat16
  device: cuda
  eval_every: 100
  save_every: 250
  seed: 0
