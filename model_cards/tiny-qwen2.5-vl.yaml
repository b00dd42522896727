# A randomly initialised Qwen2.5-VL built locally by `tread model build-tiny` (nothing is downloaded).
# It understands nothing; with grammar-constrained decoding it still answers schema-valid JSON,
# which is what the CPU smoke tests and the demo need.
name: tiny-qwen2.5-vl
description: Tiny random Qwen2.5-VL (real Qwen2 vocabulary and processors) for CPU tests and the demo
family: qwen2_5_vl
weights: $TREAD_HOME/models/tiny-qwen2.5-vl
dtype: float32
max_model_len: 8192
image:
  min_pixels: 3136   # 56x56 -> 4 vision tokens after 2x2 merging
  max_pixels: 12544  # 112x112
video:
  fps: 2.0
  min_frames: 4
  max_frames: 64
  pixels:
    min_pixels: 3136
    max_pixels: 3136
media_per_prompt:   # stage 2: 3 few-shot clips + the query; or their contact sheets (segment.input: sheets)
  images: 8
  videos: 4
backend: transformers
cpu_kv_cache_gib: 1  # vLLM's CPU build: room for its few short prompts, on a busy machine
structured_outputs:  # for the vLLM engines; the transformers backend always uses lm-format-enforcer
  backend: xgrammar
  disable_any_whitespace: true
sampling:
  temperature: 0.0
  top_p: 1.0
  max_tokens: 2048  # the longest answer the largest run settings allow (tread model list --budget)
  seed: 0
