"""Training hooks (`tread hooks lerobot | openpi | octo`, `tread stats`): what trains a policy on a mixture, written
from the datasets tread_local/export builds (the lerobot-train command, openpi's v2.1 copy, norm stats and
TrainConfig, Octo's RLDS exports and config)."""
