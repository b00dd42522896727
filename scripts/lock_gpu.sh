#!/usr/bin/env bash
# Write requirements-gpu.txt (the GPU box's exact pins: tread-local with vLLM's CUDA build, Ray and the
# rlds extra) from pyproject.toml, then check that pyproject.toml resolves within those pins on
# Python 3.11 and 3.12, linux x86_64. Only package metadata is read from PyPI; no wheel is installed.
# Needs uv (`pip install uv`, or UV=/path/to/uv). `--check` only checks the lock that is there. The pins already
# in the lock are kept where pyproject.toml still admits them (uv's preferences); `--upgrade` takes the newest.
set -euo pipefail
cd "$(dirname "$0")/.."
UV=${UV:-uv}
PLATFORM=x86_64-manylinux_2_28
EXTRAS=(--extra vllm --extra ray --extra rlds)
LOCK=requirements-gpu.txt

if [ "${1:-}" != --check ]; then
  body=$(mktemp)
  upgrade=()
  if [ "${1:-}" = --upgrade ]; then upgrade=(--upgrade); else grep -v '^#' "$LOCK" > "$body" || true; fi
  # One lock for every Python that requires-python admits: a package whose newest release dropped 3.11
  # gets two pins, each with its python_full_version marker.
  "$UV" pip compile pyproject.toml "${EXTRAS[@]}" --universal --python-version 3.11 \
    --no-header --no-annotate --quiet "${upgrade[@]}" -o "$body"
  deps=$(python3 tests/test_gpu_lock.py)  # the digest tests/test_gpu_lock.py checks
  {
    echo "# The GPU box's exact pins (scripts/setup.sh installs them where nvidia-smi lists a GPU, or with TREAD_SETUP=gpu):"
    echo "# tread-local with its vllm, ray and rlds extras, for every Python that pyproject.toml admits, written by"
    echo "# scripts/lock_gpu.sh (uv pip compile --universal), which also checks them on Python 3.11 and 3.12, linux x86_64."
    echo "# vllm is PyPI's CUDA build; torch is the CUDA build it pins. Do not edit: rerun scripts/lock_gpu.sh."
    echo "# pyproject-dependencies-sha256: $deps"
    cat "$body"
  } > "$LOCK.tmp"
  mv "$LOCK.tmp" "$LOCK"
  rm -f "$body"
fi

pins=$(grep -v '^#' "$LOCK" | sed 's/ *;.*//' | sort -u)
for version in 3.11 3.12; do
  out=$(mktemp)
  "$UV" pip compile pyproject.toml "${EXTRAS[@]}" -c "$LOCK" --python-version "$version" --python-platform "$PLATFORM" \
    --no-header --no-annotate --quiet -o "$out"
  outside=$(comm -13 <(echo "$pins") <(sort "$out"))
  if [ -n "$outside" ]; then
    echo "lock_gpu: on Python $version, pyproject.toml needs pins that $LOCK lacks:" >&2
    echo "$outside" >&2
    exit 1
  fi
  echo "lock_gpu: on Python $version ($PLATFORM), pyproject.toml resolves within $LOCK: $(wc -l < "$out") packages," \
    "$(grep -E '^(torch|vllm|transformers)==' "$out" | tr '\n' ' ')"
  rm -f "$out"
done
