"""The LeRobot v3.0 on-disk format: a reader and two writers, with pyarrow and PyAV only.

- layout: the files of a dataset and their paths (meta/, data/, videos/), the bookkeeping columns
- reader: LeRobotV3Dataset, read lazily (metadata at construction, rows, stats and frames on demand)
- writer: write_dataset (a new dataset from frames) and write_subepisodes (a derived dataset, video linked)
- language: lerobot 0.6's language columns (schema, row rules, write_language_dataset: D with them)
- video: mp4 encoding with lerobot's settings and decoding of the frames nearest to given times

Both writers' exact stats come from tread_local.formats.stats, and their folder swap (a new dataset replaces
the old one only once complete) is tread_local.atomic.staged_dir.
"""

from tread_local.errors import DatasetError
from tread_local.formats.lerobot_v3.layout import (
    BOOKKEEPING_FEATURES,
    CHUNK_SIZE,
    CODEBASE_VERSION,
    DEFAULT_DATA_PATH,
    DEFAULT_VIDEO_PATH,
    EPISODES_DIR,
    EPISODES_FILE,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
)
from tread_local.formats.lerobot_v3.reader import EpisodeMeta, LeRobotV3Dataset, VideoRef
from tread_local.formats.lerobot_v3.writer import NewEpisode, SubEpisode, WriteReport, write_dataset, write_subepisodes

__all__ = [
    "BOOKKEEPING_FEATURES",
    "CHUNK_SIZE",
    "CODEBASE_VERSION",
    "DEFAULT_DATA_PATH",
    "DEFAULT_VIDEO_PATH",
    "EPISODES_DIR",
    "EPISODES_FILE",
    "INFO_PATH",
    "STATS_PATH",
    "TASKS_PATH",
    "DatasetError",
    "EpisodeMeta",
    "LeRobotV3Dataset",
    "NewEpisode",
    "SubEpisode",
    "VideoRef",
    "WriteReport",
    "write_dataset",
    "write_subepisodes",
]
