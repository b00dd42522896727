import numpy as np
import pytest

from tread_local.cards import PixelBudget, VideoSettings
from tread_local.formats.lerobot_v3 import SEEK_GAP_S
from tread_local.sources.lerobot_v3 import open_lerobot_v3
from tread_local.video import sample_indices

PIX = PixelBudget(min_pixels=3136, max_pixels=3136)


@pytest.mark.parametrize(("length", "fps"), [(60, 10.0), (35, 10.0), (200, 20.0), (7, 15.0)])
def test_sampling_rate_matches_the_card(length, fps):
    s = VideoSettings(fps=2.0, min_frames=4, max_frames=64, pixels=PIX)
    idx, info = sample_indices(length, fps, s)
    assert len(idx) == info.frames and info.frames % 2 == 0 and info.frames >= 4
    assert idx[0] == 0 and all(0 <= i < length for i in idx) and idx == sorted(idx)
    assert not info.subsampled
    duration = length / fps
    # frame k sits at time k / info.fps on the model's axis and is the source frame nearest below it
    for k, i in enumerate(idx):
        assert i / fps <= k / info.fps + 1e-9 < (i + 1) / fps + 1e-9
    if duration * 2.0 >= 4:
        assert abs(info.fps - 2.0) <= 2.0 / duration + 1e-9


def test_long_episodes_are_subsampled_not_rejected():
    s = VideoSettings(fps=2.0, min_frames=4, max_frames=16, pixels=PIX)
    idx, info = sample_indices(2000, 20.0, s)  # 100 s would need 200 frames
    assert len(idx) == 16 and info.subsampled and info.fps == pytest.approx(0.16)
    assert idx[-1] >= 2000 - 2000 // 16


def test_frames_far_apart_are_reached_by_seeking_and_equal_a_full_decode(sample_dataset):
    """Frames more than SEEK_GAP_S apart are decoded after a seek each; the pixels are the ones a
    decode of every frame gives, in the order asked."""
    for episode in open_lerobot_v3(sample_dataset)[:2]:
        camera, n = episode.cameras[0], episode.length
        assert n / episode.fps > 3 * SEEK_GAP_S  # several runs below
        every = episode.frames(camera, range(n))
        asked = [n - 1, 0, n // 2, 1, n - 2, n // 3]
        assert np.array_equal(episode.frames(camera, asked), every[asked])
