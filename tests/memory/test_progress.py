"""Progress estimators and the interval calibration of an episode (Sec. 3.1)."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rts_torchrl.functional import accumulate_progress
from rts_torchrl.memory import (
    EnvStageProgress,
    KalmanProgressSmoother,
    ProgressEstimator,
    calibrate_episode,
    evaluation_steps,
)

F64 = torch.float64


def recursion(deltas):
    """v_0 = 0, v_m = v_{m-1} + (100 - v_{m-1}) c_m / 100, term by term."""
    v = [0.0]
    for c in deltas:
        v.append(v[-1] + (100.0 - v[-1]) * float(c) / 100.0)
    return v


class FixedCritic:
    """A stand-in learned critic: returns preset interval changes and records its input."""

    signal_key = ("observation", "image")

    def __init__(self, changes):
        self.changes = torch.tensor(changes, dtype=F64)
        self.seen = None

    def deltas(self, signal):
        self.seen = signal
        return self.changes


class TestEvaluationSteps:
    @pytest.mark.parametrize(
        "num_steps, interval, expected",
        [
            (7, 3, [0, 3, 6, 7]),
            (6, 3, [0, 3, 6]),
            (5, 1, [0, 1, 2, 3, 4, 5]),
            (2, 5, [0, 2]),
            (0, 1, [0]),
            (9, 2, [0, 2, 4, 6, 8, 9]),
        ],
    )
    def test_hand_values(self, num_steps, interval, expected):
        assert evaluation_steps(num_steps, interval).tolist() == expected

    def test_invalid(self):
        with pytest.raises(ValueError, match="interval"):
            evaluation_steps(5, 0)
        with pytest.raises(ValueError, match="num_steps"):
            evaluation_steps(-1, 1)


class TestCalibrateEpisode:
    def test_hand_computation_interval_two(self):
        # T = 5 decisions, Delta = 2: evaluation times {0, 2, 4} u {5}
        # stages there 0, 2, 4, 3 of 4 -> p = 0, 50, 100, 75
        # c_1 = 100 (50 - 0) / 100 = 50, c_2 = 100 (100 - 50) / 50 = 100, c_3 = 0 (complete)
        signal = torch.tensor([0, 3, 2, 1, 4, 3])
        cal = calibrate_episode(signal, 5, estimator=EnvStageProgress(4), interval=2)
        assert cal.steps.tolist() == [0, 2, 4, 5]
        torch.testing.assert_close(cal.progress, torch.tensor([0.0, 50.0, 100.0, 100.0]))
        assert cal.score == 1.0 and cal.peak_step == 4 and cal.accepted

    def test_custom_critic_values(self):
        # c = 50, 50, -20 -> v = 0, 50, 75, 70: P = 0.75 at m = 2 (t = 2 Delta = 6)
        critic = FixedCritic([50.0, 50.0, -20.0])
        frames = [f"frame{t}" for t in range(10)]
        cal = calibrate_episode(frames, 9, estimator=critic, interval=3, eta=0.7)
        assert critic.seen == ["frame0", "frame3", "frame6", "frame9"]  # only evaluation times
        torch.testing.assert_close(cal.progress, torch.tensor(recursion([50, 50, -20]), dtype=F64))
        assert cal.score == pytest.approx(0.75)
        assert cal.peak_step == 6 and cal.accepted
        assert not calibrate_episode(frames, 9, estimator=critic, interval=3).accepted

    def test_earliest_peak_and_eta_boundary(self):
        critic = FixedCritic([60.0, 0.0, -10.0, 0.0])
        cal = calibrate_episode(torch.zeros(5), 4, estimator=critic, eta=0.6)
        # v = 0, 60, 60, 56, 56: the first 60 is the peak; P = 0.6 meets eta = 0.6
        assert cal.peak_step == 1 and cal.accepted and cal.score == pytest.approx(0.6)

    def test_critic_protocol(self):
        assert isinstance(FixedCritic([0.0]), ProgressEstimator)
        assert isinstance(EnvStageProgress(), ProgressEstimator)
        assert isinstance(KalmanProgressSmoother(EnvStageProgress()), ProgressEstimator)

        class NoKey:
            def deltas(self, signal):
                return torch.zeros(len(signal) - 1)

        # an estimator must say which signal it reads
        assert not isinstance(NoKey(), ProgressEstimator)

    def test_signal_keys(self):
        assert EnvStageProgress().signal_key == "stage"
        assert EnvStageProgress(1, signal_key="success").signal_key == "success"
        assert EnvStageProgress(4, signal_key=("robot", "stage")).signal_key == ("robot", "stage")
        # the smoother reads what it smooths
        smooth = KalmanProgressSmoother(EnvStageProgress(1, signal_key="success"))
        assert smooth.signal_key == "success"
        assert KalmanProgressSmoother(FixedCritic([0.0])).signal_key == ("observation", "image")
        for bad in ("", 3, None):
            with pytest.raises(TypeError, match="signal_key"):
                EnvStageProgress(4, signal_key=bad)

    def test_errors(self):
        est = EnvStageProgress(4)
        with pytest.raises(ValueError, match="num_steps \\+ 1"):
            calibrate_episode(torch.zeros(4), 4, estimator=est)
        with pytest.raises(ValueError, match="eta"):
            calibrate_episode(torch.zeros(5), 4, estimator=est, eta=0.0)
        with pytest.raises(ValueError, match="changes"):
            calibrate_episode(torch.zeros(5), 4, estimator=FixedCritic([10.0]))


class TestEnvStageProgress:
    def test_docstring_values(self):
        c = EnvStageProgress(4).deltas(torch.tensor([0, 1, 3, 4, 2]))
        # by hand: 25, 100 (75 - 25) / 75, 100 (100 - 75) / 25, 0 after completion
        torch.testing.assert_close(c, torch.tensor([25.0, 200.0 / 3.0, 100.0, 0.0]))

    @settings(max_examples=50, deadline=None)
    @given(
        st.integers(1, 6).flatmap(
            lambda s: st.tuples(st.just(s), st.lists(st.integers(0, s), min_size=1, max_size=12))
        )
    )
    def test_monotone_stages_reproduce_progress(self, case):
        stages_count, increments = case
        stages = np.minimum(np.cumsum(increments), stages_count)
        stages = np.concatenate([[0], stages])
        v = accumulate_progress(EnvStageProgress(stages_count).deltas(torch.tensor(stages)))
        np.testing.assert_allclose(v.numpy(), 100.0 * stages / stages_count, atol=1e-4)

    def test_regression_reproduced(self):
        # a drop that the recursion can express: p = 0, 50, 25, 75, 100
        stages = torch.tensor([0, 2, 1, 3, 4])
        c = EnvStageProgress(4).deltas(stages)
        torch.testing.assert_close(c, torch.tensor([50.0, -50.0, 200.0 / 3.0, 100.0]))
        torch.testing.assert_close(accumulate_progress(c), 25.0 * stages.float())

    def test_completion_is_absorbing(self):
        c = EnvStageProgress(2).deltas(torch.tensor([0, 2, 1, 0]))
        torch.testing.assert_close(accumulate_progress(c), torch.tensor([0.0, 100.0, 100.0, 100.0]))

    def test_boolean_success_signal(self):
        c = EnvStageProgress(1).deltas(torch.tensor([False, False, True]))
        torch.testing.assert_close(accumulate_progress(c), torch.tensor([0.0, 0.0, 100.0]))

    def test_errors(self):
        with pytest.raises(ValueError, match="num_stages"):
            EnvStageProgress(0)
        with pytest.raises(ValueError, match="1-D"):
            EnvStageProgress().deltas(torch.zeros(2, 3))

    def test_single_evaluation_gives_no_change(self):
        assert EnvStageProgress().deltas(torch.tensor([3])).numel() == 0


def numpy_kalman(measurements, r, q):
    """Constant-velocity Kalman filter written out: predict, update, clip the level to 0..100."""
    x = np.zeros(2)
    p = np.eye(2) * 10.0
    f = np.array([[1.0, 1.0], [0.0, 1.0]])
    h = np.array([1.0, 0.0])
    qm = np.array([[0.25 * q, 0.5 * q], [0.5 * q, q]])
    out = [0.0]
    for z in measurements:
        x = f @ x
        p = f @ p @ f.T + qm
        s = h @ p @ h + r
        k = p @ h / s
        x = x + k * (z - h @ x)
        p = (np.eye(2) - np.outer(k, h)) @ p
        out.append(float(np.clip(x[0], 0.0, 100.0)))
    return np.array(out)


class TestKalmanProgressSmoother:
    @pytest.mark.parametrize(
        "stages",
        [
            [0, 1, 2, 3, 4, 4, 4, 4],
            [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 4, 4, 4, 4],
            [0, 4, 4, 4],
            [0, 1, 1, 2, 1, 3, 4, 2],
        ],
    )
    def test_matches_written_out_filter(self, stages):
        smoother = KalmanProgressSmoother(EnvStageProgress(4), measurement_noise=25.0,
                                          process_noise=4.0)
        c = smoother.deltas(torch.tensor(stages))
        assert c.shape == (len(stages) - 1,)
        assert torch.isfinite(c).all() and (c.abs() <= 100.0).all()
        raw = accumulate_progress(EnvStageProgress(4).deltas(torch.tensor(stages)))
        smooth = numpy_kalman(raw[1:].numpy(), 25.0, 4.0)
        # accumulating the changes gives back the filtered level until it reaches 100,
        # which is absorbing
        hit = np.flatnonzero(smooth >= 100.0)
        expected = smooth.copy()
        if hit.size:
            expected[hit[0]:] = 100.0
        np.testing.assert_allclose(accumulate_progress(c).numpy(), expected, atol=1e-4)

    def test_monotone_signal_gives_monotone_curve(self):
        stages = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 4, 4, 4, 4])
        v = accumulate_progress(KalmanProgressSmoother(EnvStageProgress(4)).deltas(stages))
        assert (v.diff() >= -1e-6).all()
        assert v[-1] == pytest.approx(100.0, abs=1e-3)

    def test_noisy_signal_stays_in_range(self):
        gen = torch.Generator().manual_seed(0)
        stages = torch.randint(0, 5, (40,), generator=gen)
        c = KalmanProgressSmoother(EnvStageProgress(4), measurement_noise=1.0,
                                   process_noise=50.0).deltas(stages)
        assert torch.isfinite(c).all() and (c.abs() <= 100.0).all()
        v = accumulate_progress(c)
        assert (v >= -1e-6).all() and (v <= 100.0 + 1e-6).all()

    def test_used_by_calibrate_episode(self):
        stages = torch.tensor([0, 1, 2, 3, 4, 4, 4, 4])
        cal = calibrate_episode(stages, 7, estimator=KalmanProgressSmoother(EnvStageProgress(4)))
        assert cal.score == pytest.approx(1.0) and cal.peak_step == 5 and cal.accepted

    def test_invalid_noise(self):
        with pytest.raises(ValueError, match="noise"):
            KalmanProgressSmoother(EnvStageProgress(), measurement_noise=0.0)
        with pytest.raises(ValueError, match="noise"):
            KalmanProgressSmoother(EnvStageProgress(), process_noise=-1.0)
