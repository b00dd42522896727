# The CPU smoke path: a few LoRA steps on the tiny random model (tread model build-tiny), seconds.
# tread finetune train --config finetune/tiny-smoke.yaml --labels <dataset>.tread/labels.jsonl
model:
  card: tiny-qwen2.5-vl
data:
  stages: [decompose, segment, diversify]
  eval_fraction: 0.25   # whole episodes held out for the eval loss
lora:
  r: 8
  alpha: 16
  dropout: 0.0
train:
  method: lora          # full: every language-model weight instead (LoRA cannot make the random base segment; scripts/bench_finetune.py)
  steps: 6
  batch_size: 2
  grad_accum: 1
  lr: 2.0e-3
  schedule: constant
  dtype: float32
  device: cpu
  threads: 1            # shared 2-core machines: 1 thread contends least
  eval_every: 3
  save_every: 3
  seed: 0
