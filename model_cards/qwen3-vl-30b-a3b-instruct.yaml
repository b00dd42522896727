# Qwen3-VL-30B-A3B-Instruct (Apache-2.0, see the model's page). Nothing is downloaded:
# point weights at a local folder, or keep the hub id if the weights are already in the local hub cache.
name: qwen3-vl-30b-a3b-instruct
description: Qwen3-VL 30B-A3B Instruct (MoE, 3B active)
family: qwen3_vl_moe
weights: Qwen/Qwen3-VL-30B-A3B-Instruct
dtype: bfloat16
max_model_len: 32768
image:               # stage 1 and 3 first frames: 256..1024 vision tokens (32x32 pixels each)
  min_pixels: 262144   # 256 * 32 * 32
  max_pixels: 1048576  # 1024 * 32 * 32
video:
  fps: 2.0           # Qwen3-VL's default rate; each 2-frame patch is told its time as text (<t seconds>)
  min_frames: 4
  max_frames: 768    # longer episodes are subsampled uniformly, and that is recorded in the labels
  pixels:            # at most 256 vision tokens per 2 frames, so 4 clips (3 few-shot + query) fit; Qwen3-VL's
    min_pixels: 65536    # processor applies min_pixels to the whole clip: small frames are not upscaled
    max_pixels: 262144   # 256 * 32 * 32
media_per_prompt:   # stage 2: 3 few-shot clips + the query; or their contact sheets (segment.input: sheets)
  images: 8
  videos: 4
backend: vllm
tensor_parallel: 2  # bf16 weights ~62 GB: two 80 GB GPUs per engine (Ray executor default)
structured_outputs:
  backend: xgrammar
  disable_any_whitespace: true
sampling:
  temperature: 0.0
  top_p: 1.0
  max_tokens: 2048  # the longest answer the largest run settings allow (tread model list --budget)
  seed: 0
