# A randomly initialised Qwen3-VL built locally by `tread model build-tiny --card tiny-qwen3-vl` (nothing is
# downloaded). It understands nothing; with grammar-constrained decoding it still answers schema-valid JSON,
# which is what the CPU tests need. Its prompts are a real Qwen3-VL's (processors, template, timestamps).
name: tiny-qwen3-vl
description: Tiny random Qwen3-VL (real Qwen3 vocabulary and processors) for CPU tests
family: qwen3_vl
weights: $TREAD_HOME/models/tiny-qwen3-vl
dtype: float32
max_model_len: 8192
image:
  min_pixels: 4096   # 64x64 -> 4 vision tokens after 2x2 merging of 16 px patches
  max_pixels: 16384  # 128x128
video:
  fps: 2.0
  min_frames: 4
  max_frames: 64
  pixels:            # per frame; Qwen3-VL's processor floors it at 1.05 x min_pixels (64x64 frames)
    min_pixels: 4096
    max_pixels: 4096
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
