"""LoRA fine-tuning of the VLM on tread-local labels: training data, training, merging."""
