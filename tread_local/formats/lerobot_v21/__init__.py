"""The LeRobot v2.1 on-disk format (v2.0 too, for reading): a reader and a writer, with pyarrow and PyAV only.

- layout: the files of a dataset and their paths (meta/*.jsonl, one data parquet and one mp4 per episode)
- reader: LeRobotV21Dataset, a v2.x dataset read as the LeRobot v3.0 dataset it maps onto (nothing converted)
- writer: write_v21, a v2.1 copy of a v3.0 dataset for readers pinned to v2.1 (openpi), video re-encoded
"""

from tread_local.formats.lerobot_v21.layout import CODEBASE_VERSION, READ_VERSIONS
from tread_local.formats.lerobot_v21.reader import LeRobotV21Dataset
from tread_local.formats.lerobot_v21.writer import ENCODINGS, V21Report, VideoMode, video_files, write_v21

__all__ = [
    "CODEBASE_VERSION",
    "ENCODINGS",
    "READ_VERSIONS",
    "LeRobotV21Dataset",
    "V21Report",
    "VideoMode",
    "video_files",
    "write_v21",
]
