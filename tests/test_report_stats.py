"""Statistics over seeds in sfjax.report: Welch's p, the bootstrap interval of a mean over seeds,
the learning-curve band and the reachable reward range it is clipped to. Synthetic numbers and
configs only: no env is built and nothing is trained."""

import numpy as np
import pytest
from scipy import stats

from sfjax import report
from sfjax.cli import compose
from sfjax.mazes import env as env_lib, layout as layout_lib


@pytest.mark.parametrize(
    "x, y",
    [
        ([0.6, 0.7], [0.2, 0.3]),
        ([0.54, 0.62, 0.58, 0.7, 0.66], [0.5, 0.44, 0.61]),  # unequal sizes and spreads
        ([1.0, 1.0, 1.0], [0.2, 0.4, 0.1, 0.3]),  # no spread on one side: df from the other
    ],
)
@pytest.mark.filterwarnings("ignore:Precision loss occurred:RuntimeWarning")  # scipy's, on the constant side
def test_welch_p_is_scipys_unequal_variance_t_test(x, y):
    t, p = report.welch(x, y)
    ref = stats.ttest_ind(x, y, equal_var=False)
    assert t == pytest.approx(ref.statistic, rel=1e-12)
    assert p == pytest.approx(ref.pvalue, rel=1e-9)
    assert report.welch_t(x, y) == t
    assert report.welch(y, x) == pytest.approx((-t, p))


def test_welch_has_no_p_without_two_values_a_side_or_without_spread():
    assert report.welch([0.5], [0.1, 0.2]) is None
    assert report.welch([0.5, 0.5], [0.1, 0.1]) is None
    t, p = report.welch([0.1, 0.2, 0.3], [0.1, 0.2, 0.3])
    assert (t, p) == (0.0, 1.0)


def test_bootstrap_interval_holds_the_mean_and_is_reproducible():
    rates = [0.62, 0.7, 0.48, 0.9, 0.56, 0.66]
    mu, lo, hi = report.mean_ci(rates)
    assert mu == pytest.approx(np.mean(rates))
    assert min(rates) <= lo < mu < hi <= max(rates)
    assert report.mean_ci(list(rates)) == (mu, lo, hi)  # a fixed generator: the same interval again
    assert report.mean_ci(rates, seed=1) != (mu, lo, hi)  # ... and it is the generator that fixes it
    ref = stats.bootstrap(
        (np.array(rates),), np.mean, method="percentile", n_resamples=9999, rng=np.random.default_rng(0)
    ).confidence_interval
    assert (lo, hi) == (ref.low, ref.high)
    wide = report.mean_ci(rates, confidence=0.99)
    assert wide[1] <= lo and wide[2] >= hi


def test_bootstrap_gives_no_interval_below_two_seeds():
    mu, lo, hi = report.mean_ci([0.4, None, float("nan")])
    assert mu == 0.4 and np.isnan(lo) and np.isnan(hi)
    assert all(np.isnan(report.mean_ci([])))


def test_reward_bounds_follow_the_env_config():
    default = env_lib.EnvConfig()
    assert report.reward_bounds(default) == pytest.approx((200 * (-0.04 - 0.96), 1.0))
    assert report.reward_bounds(env_lib.EnvConfig(step_limit=50, collision_reward=0.0)) == pytest.approx((-2.0, 1.0))
    # a positive step reward: the best episode runs to the limit and then reaches the goal
    positive = env_lib.EnvConfig(step_limit=10, step_reward=0.1, collision_reward=0.0)
    assert report.reward_bounds(positive) == pytest.approx((1.0, 9 * 0.1 + 1.0))


@pytest.mark.parametrize("task", ["tiny", "map3", "map5_to_map6"])
def test_stage_env_configs_are_the_runs_own(task):
    """The env of every stage read back from a run's config.yaml sections is the one the run
    builds (``compose.build``): layout header, task overrides, per-stage overrides."""
    cfg = compose.compose([f"task={task}"])
    setup = compose.build(cfg)
    want = {
        m: env_lib.make_config(layout_lib.load(src), **ov)
        for m, src, ov in zip(setup.maps, setup.sources, setup.env_overrides)
    }
    assert report.stage_env_configs(compose.train_config(cfg)) == want
    bounds = report.reward_bounds_by_map([compose.train_config(cfg)])
    assert bounds == {m: report.reward_bounds(ec) for m, ec in want.items()}
    assert report.stage_env_configs({"task": {"stages": ["no_such_map"]}}) == {}


def test_seed_band_stays_within_the_reachable_range():
    lo_r, hi_r = -50 * 1.0, 1.0  # task=tiny: 50 steps of -0.04 - 0.96 at worst, the goal's +1 at best
    per_step = [
        [-50.0, -50.0, -50.0],  # every seed at the floor
        [-50.0, -12.0, 1.0],
        [0.9, 1.0, 1.0, 0.96],  # near the goal reward: the band may not pass +1
        [1.0, 1.0],
        [0.3],  # one seed: no band
    ]
    m, lo, hi = report.seed_band(per_step, (lo_r, hi_r))
    assert m == pytest.approx([np.mean(v) for v in per_step])
    ok = ~np.isnan(lo)
    assert list(ok) == [True, True, True, True, False]
    assert np.all(lo[ok] >= lo_r) and np.all(hi[ok] <= hi_r)
    assert np.all(lo[ok] <= m[ok]) and np.all(m[ok] <= hi[ok])
    # the clip itself: a band reaching past the range is cut at its ends
    _, lo2, hi2 = report.seed_band([[0.2, 0.8]], (0.3, 0.5))
    assert (lo2[0], hi2[0]) == (0.3, 0.5)


def _eval_rows(stage, task_map, per_seed):
    return [
        {"event": "eval", "stage": stage, "task": 0, "map": task_map, "task_map": task_map, "env_steps": st,
         "reward_mean": list(v), "success_rate": [0.5] * len(v)}
        for st, v in per_seed.items()
    ]  # fmt: skip


def test_run_curves_are_the_mean_and_interval_over_seeds_clipped():
    per_seed = {0: [-50.0, -50.0, -49.0], 1000: [0.2, 0.9, 1.0], 2000: [1.0, 1.0, 0.98]}
    rows = _eval_rows(0, "map1", per_seed)
    x, y, lo, hi = report._curves(rows, 0, {"map1": (-50.0, 1.0)})["map1"]
    assert list(x) == [0, 1000, 2000]
    for i, v in enumerate(per_seed.values()):
        assert y[i] == pytest.approx(np.mean(v))
        assert (lo[i], hi[i]) == pytest.approx(report.mean_ci(v)[1:])
        assert -50.0 <= lo[i] <= y[i] <= hi[i] <= 1.0


def test_eval_frame_has_a_row_per_test_and_seed():
    rows = [
        dict(event="train", stage=0, env_steps=10),
        dict(
            event="eval",
            stage=0,
            map="map1",
            task=0,
            task_map="map1",
            env_steps=0,
            reward_mean=[-1.0, -0.5],
            reward_std=0.2,
            success_rate=[0.0, None],
        ),
        dict(event="eval", stage=1, map="map2", task=0, task_map="map1", env_steps=5, reward_mean=0.3),
    ]
    df = report.eval_frame(rows)
    assert list(df.columns) == list(report.EVAL_COLUMNS) and len(df) == 3
    assert df["seed_index"].tolist() == [0, 1, 0] and df["reward_mean"].tolist() == [-1.0, -0.5, 0.3]
    assert df["reward_std"].tolist()[:2] == [0.2, 0.2]  # one value for all seeds repeats
    assert df["success_rate"].isna().tolist() == [False, True, True]
    assert df["stage"].tolist() == [0, 0, 1] and df["map"].tolist() == ["map1", "map1", "map2"]
