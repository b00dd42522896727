# Qwen2.5-VL-72B-Instruct (Apache-2.0 / Qwen licence, see the model's page). Nothing is downloaded:
# point weights at a local folder, or keep the hub id if the weights are already in the local hub cache.
name: qwen2.5-vl-72b-instruct
description: Qwen2.5-VL 72B Instruct
family: qwen2_5_vl
weights: Qwen/Qwen2.5-VL-72B-Instruct
dtype: bfloat16
max_model_len: 32768
image:               # stage 1 and 3 first frames: 256..1024 vision tokens
  min_pixels: 200704   # 256 * 28 * 28
  max_pixels: 802816   # 1024 * 28 * 28
video:
  fps: 2.0           # Qwen2.5-VL's training rate; fps > 2 breaks its temporal ids (field-notes)
  min_frames: 4
  max_frames: 768    # longer episodes are subsampled uniformly, and that is recorded in the labels
  pixels:            # per frame: 64..256 vision tokens per 2 frames, so 4 clips (3 few-shot + query) fit
    min_pixels: 50176    # 64 * 28 * 28
    max_pixels: 200704   # 256 * 28 * 28
media_per_prompt:   # stage 2: 3 few-shot clips + the query; or their contact sheets (segment.input: sheets)
  images: 8
  videos: 4
backend: vllm
tensor_parallel: 4  # bf16 weights ~145 GB: four 80 GB GPUs per engine (Ray executor default)
structured_outputs:
  backend: xgrammar
  disable_any_whitespace: true
sampling:
  temperature: 0.0
  top_p: 1.0
  max_tokens: 2048  # the longest answer the largest run settings allow (tread model list --budget)
  seed: 0
