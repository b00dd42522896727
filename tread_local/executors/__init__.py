"""Executors: where the runner's stages run. `local` is tread_local.runner.Runner in this process;
`ray` (ray_executor.py) runs the same Runner on shards of the episode list in Ray actors and merges
their outputs (shards.py). The stages never know which one runs them."""
