"""Sensor stream → trajectory: the decision clock, gaps, decisions, camera, rewards."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from opere_rl import keys
from opere_rl.errors import OpereError
from opere_rl.messages import Pose2D
from opere_rl.io.stream import reorder_by_stamp
from opere_rl.io.trajectories import ReadReport, TrajectoryOptions, build_episodes, square_image
from opere_rl.rewards import RewardWeights
from tests.streams import corridor_stream

T0 = 100.0


def episodes_of(stream, report=None, **options):
    return list(build_episodes(stream, TrajectoryOptions(**options), source="corridor.log", report=report, **_flags(stream)))


def _flags(stream):
    names = {type(m).__name__ for m in stream}
    return {"camera": "CameraFrame" in names, "decisions": "Decision" in names}


def test_clock_ticks_at_the_decision_rate_and_sees_the_latest_messages():
    (episode,) = episodes_of(corridor_stream(5.0))
    assert episode.shape == (10,)  # ticks at t = 0, 0.5, ..., 5.0
    expected_x = 0.25 * np.arange(11)  # 0.5 m/s
    np.testing.assert_allclose(episode[keys.POSE][:, 0].numpy(), expected_x[:-1], atol=1e-6)
    np.testing.assert_allclose(episode[keys.NEXT, keys.POSE][:, 0].numpy(), expected_x[1:], atol=1e-6)
    assert episode[keys.STEP].tolist() == list(range(10))
    assert episode[keys.EPISODE].tolist() == [0] * 10
    assert episode[keys.MAP_IMAGE].dtype == torch.uint8 and episode[keys.MAP_IMAGE].shape[1:] == (3, 64, 64)
    assert keys.PIXELS not in episode.keys() and keys.ACTION not in episode.keys()
    done = episode[keys.NEXT, keys.DONE].squeeze(-1)
    assert done.tolist() == [False] * 9 + [True]
    assert torch.equal(episode[keys.NEXT, keys.TERMINATED].squeeze(-1), done)
    assert not episode[keys.NEXT, keys.TRUNCATED].any()


def test_reward_is_the_weighted_coverage_gain():
    (episode,) = episodes_of(corridor_stream(5.0, detections={1.0: (1, 2), 2.0: (2, 3)}))
    gain = episode[keys.NEXT, keys.COVERAGE] - episode[keys.COVERAGE]
    w = RewardWeights()
    expected = w.camera * gain[:, 0] + w.lidar * gain[:, 1] + w.objects * gain[:, 2]
    torch.testing.assert_close(episode[keys.NEXT, keys.REWARD].squeeze(-1), expected)
    objects = episode[keys.NEXT, keys.COVERAGE][:, 2].tolist()
    # Ticks at 0.5, 1.0, ...: two objects from t = 1.0, a third from t = 2.0.
    assert objects[:4] == [0, 2, 2, 3] and objects[-1] == 3
    assert (gain[:, :2] >= 0).all() and gain[:, 1].sum() > 0


def test_a_gap_splits_the_episode_and_is_reported():
    report = ReadReport("corridor.log")
    first, second = episodes_of(corridor_stream(15.0, silent=(2.0, 9.5)), report=report)
    # Scans stop after t = 1.9; the tick at 7.0 is the first more than 5 s later.
    assert first.shape == (13,)  # ticks 0 .. 6.5
    assert first[keys.NEXT, keys.TRUNCATED][-1].item() and not first[keys.NEXT, keys.TERMINATED][-1].item()
    assert second.shape == (11,)  # ticks 9.5 .. 15.0
    assert second[keys.POSE][0, 0].item() == pytest.approx(0.5 * 9.5)
    assert second[keys.EPISODE].unique().tolist() == [1]
    assert second[keys.NEXT, keys.TERMINATED][-1].item()
    assert [(g.stream, g.start, g.end) for g in report.gaps] == [("scan", pytest.approx(T0 + 1.9), pytest.approx(T0 + 7.0))]
    assert report.episodes == 2 and report.steps == 24
    # A fresh map after the gap: coverage starts over.
    assert second[keys.COVERAGE][0, 1] < first[keys.COVERAGE][-1, 1]


def test_gap_policy_error_names_the_stream_and_the_log():
    with pytest.raises(OpereError, match=r"corridor\.log.*scan stream silent"):
        episodes_of(corridor_stream(15.0, silent=(2.0, 9.5)), on_gap="error")


def test_gap_policy_hold_keeps_one_episode():
    (episode,) = episodes_of(corridor_stream(15.0, silent=(2.0, 9.5)), on_gap="hold")
    assert episode.shape == (30,)


def test_decisions_drive_the_steps_and_carry_the_action_and_propensities():
    (episode,) = episodes_of(corridor_stream(3.0, decisions_hz=2.0))
    assert episode.shape == (6,)  # 7 decisions: the last one is the final state
    messages = [5 * k for k in range(6)]  # the 10 Hz index of each decision
    assert episode[keys.ACTION].tolist() == [i % 3 for i in messages]
    probs = torch.tensor([0.5, 0.3, 0.2])
    torch.testing.assert_close(episode[keys.ACTION_LOG_PROB], probs.log()[episode[keys.ACTION]])
    torch.testing.assert_close(episode[keys.BEHAVIOUR_ACTION_PROBS], probs.expand(6, 3))
    expected_candidates = torch.stack([torch.arange(18.0).reshape(3, 6) + i for i in messages])
    torch.testing.assert_close(episode[keys.CANDIDATES], expected_candidates)
    torch.testing.assert_close(episode[keys.NEXT, keys.CANDIDATES][-1], torch.arange(18.0).reshape(3, 6) + 30)
    np.testing.assert_allclose(episode[keys.POSE][:, 0].numpy(), 0.25 * np.arange(6), atol=1e-6)


def test_camera_frames_become_square_pixels_of_the_latest_frame():
    (episode,) = episodes_of(corridor_stream(2.0, camera=True), camera_size=32)
    assert episode[keys.PIXELS].shape == (4, 3, 32, 32) and episode[keys.PIXELS].dtype == torch.uint8
    # The frame at 10 Hz index i is filled with the value i; ticks every 5 frames.
    assert [int(p.unique().item()) for p in episode[keys.PIXELS]] == [0, 5, 10, 15]
    assert int(episode[keys.NEXT, keys.PIXELS][-1].unique().item()) == 20


def test_square_image_crops_the_centre_and_averages_areas():
    image = np.zeros((4, 8, 3), dtype=np.uint8)
    image[:, :2] = image[:, 6:] = 255  # borders cropped away
    image[:2, 2:4], image[:2, 4:6], image[2:, 2:4], image[2:, 4:6] = 10, 20, 30, 40
    np.testing.assert_array_equal(square_image(image, 4)[0], [[10, 10, 20, 20], [10, 10, 20, 20], [30, 30, 40, 40], [30, 30, 40, 40]])
    np.testing.assert_array_equal(square_image(image, 2)[1], [[10, 20], [30, 40]])


def test_reorder_sorts_within_the_window_and_rejects_older_messages():
    stamps = [0.0, 0.3, 0.1, 0.6, 0.5, 1.2, 0.9, 2.0]
    ordered = [m.stamp for m in reorder_by_stamp(iter(Pose2D(t, 0, 0, 0) for t in stamps), 0.5, "log")]
    assert ordered == sorted(stamps)
    with pytest.raises(OpereError, match="non-monotonic timestamps"):
        list(reorder_by_stamp(iter(Pose2D(t, 0, 0, 0) for t in [0.0, 1.0, 2.0, 0.2]), 0.5, "log"))


def test_end_decisions_close_episodes_with_their_flag_and_a_fresh_map():
    def episode(t0, end):
        stream = corridor_stream(2.0, decisions_hz=2.0, t0=t0)
        last = max(i for i, m in enumerate(stream) if type(m).__name__ == "Decision")
        final = stream[last]
        stream[last] = type(final)(final.stamp, final.candidates, final.mask, -1, final.probs, end)
        return stream

    first, second = episodes_of(episode(T0, "truncated") + episode(T0 + 10.0, "terminated"))
    assert first.shape == second.shape == (4,)  # decisions at 0, 0.5, 1.0, 1.5 and the final state at 2.0
    assert first[keys.NEXT, keys.TRUNCATED][-1].item() and not first[keys.NEXT, keys.TERMINATED][-1].item()
    assert second[keys.NEXT, keys.TERMINATED][-1].item() and not second[keys.NEXT, keys.TRUNCATED][-1].item()
    assert (first[keys.ACTION] >= 0).all() and (second[keys.ACTION] >= 0).all()
    torch.testing.assert_close(first[keys.COVERAGE], second[keys.COVERAGE])  # the same drive on a fresh map
