"""RolloutBuffer (the learner node's transition assembly) and LearnerNodeConfig validation, without ROS.

The learner node itself runs in real processes in tests/test_system.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from rm_discriminator.core.rollout_buffer import RolloutBuffer, fill_missing_values
from rm_msgs_py.errors import ConfigError

SHAPE = (1, 2, 2)


def frame(value: int) -> np.ndarray:
    return np.full(SHAPE, value, dtype=np.uint8)


def stack_values(stack: np.ndarray) -> list[int]:
    return [int(v) for v in stack[:, 0, 0]]


def test_transitions_across_an_episode_end_with_out_of_order_delivery():
    buf = RolloutBuffer(num_envs=1, k=3, frame_shape=SHAPE, action_dim=1, steps_per_env=4)
    # episode 0: frames t=0..2 (t=2 terminated); episode 1: t=0..2. Actions sometimes arrive after the next frame.
    buf.add_frame(0, 0, 0, "running", frame(10))
    buf.add_frame(0, 0, 1, "running", frame(11))  # frame t=1 before the action for t=0
    buf.add_action(0, 0, 0, 0, -1.0, np.array([0.5]))
    buf.add_action(0, 0, 1, 0, -1.1, np.array([0.6]))
    buf.add_frame(0, 0, 2, "terminated", frame(12))
    buf.add_frame(0, 1, 0, "running", frame(20))
    buf.add_action(0, 1, 0, 0, -2.0, np.array([0.7]))
    buf.add_frame(0, 1, 0, "running", frame(20))  # republished by the simulator: ignored
    buf.add_frame(0, 1, 1, "running", frame(21))
    buf.add_action(0, 1, 1, 0, -2.1, np.array([0.8]))
    assert not buf.ready
    buf.add_frame(0, 1, 2, "truncated", frame(22))
    assert buf.ready
    r = buf.pop_rollout()
    assert r.obs.shape == (4, 1, 3, 2, 2) and r.obs.flags.c_contiguous
    assert [stack_values(r.obs[t, 0]) for t in range(4)] == [
        [10, 10, 10],
        [10, 10, 11],
        [20, 20, 20],
        [20, 20, 21],
    ]
    assert [stack_values(r.next_obs[t, 0]) for t in range(4)] == [
        [10, 10, 11],
        [10, 11, 12],  # the true final frame of episode 0, not the first of episode 1
        [20, 20, 21],
        [20, 21, 22],
    ]
    assert r.terminated[:, 0].tolist() == [False, True, False, False]
    assert r.truncated[:, 0].tolist() == [False, False, False, True]
    np.testing.assert_allclose(r.actions[:, 0, 0], [0.5, 0.6, 0.7, 0.8])
    np.testing.assert_allclose(r.log_probs[:, 0], [-1.0, -1.1, -2.0, -2.1])
    assert buf.counters["repeated_frames"] == 1
    assert not buf.ready and buf.pop_rollout() is None


def test_values_computed_during_collection_come_with_the_rollout():
    buf = RolloutBuffer(num_envs=2, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=2)
    for e in range(2):
        for t in range(3):
            buf.add_frame(e, 0, t, "running", frame(10 * e + t))
            if t < 2:
                buf.add_action(e, 0, t, 0, -1.0, np.array([0.1]))
    refs, stacks = buf.unvalued(3)  # env 0's two transitions, then env 1's first
    assert [stack_values(s) for s in stacks] == [[0, 0], [0, 1], [10, 10]]
    buf.set_values(refs, np.array([1.0, 2.0, 3.0]))
    refs, stacks = buf.unvalued(3)
    assert [stack_values(s) for s in stacks] == [[10, 11]]
    partial = buf.pop_rollout()
    assert partial.values is None  # one value missing: the update computes them all
    buf = RolloutBuffer(num_envs=1, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=2)
    for t in range(3):
        buf.add_frame(0, 0, t, "running", frame(t))
        if t < 2:
            buf.add_action(0, 0, t, 0, -1.0, np.array([0.1]))
    refs, _ = buf.unvalued(8)
    buf.set_values(refs, np.array([4.0, 5.0]))
    assert buf.unvalued(8)[0] == []
    np.testing.assert_array_equal(buf.pop_rollout().values, [[4.0], [5.0]])
    with pytest.raises(ValueError):
        buf.set_values(refs, np.array([1.0]))  # one value per transition


def test_values_completed_after_the_rollout_come_in_the_chunks_of_the_collection():
    """A rollout valued partly during collection and completed by fill_missing_values gets the values in the same
    passes (the same states together) as one valued entirely by the buffer once complete."""

    def filled(buf: RolloutBuffer) -> None:
        for e in range(2):
            for t in range(6):
                buf.add_frame(e, 0, t, "running", frame(10 * e + t))
                if t < 5:
                    buf.add_action(e, 0, t, 0, -1.0, np.array([0.1]))

    def value_fn(passes: list):
        def fn(stacks: np.ndarray) -> np.ndarray:
            passes.append([stack_values(s)[-1] for s in stacks])
            return np.array([s[-1, 0, 0] for s in stacks], np.float32)

        return fn

    by_buffer: list = []
    buf = RolloutBuffer(num_envs=2, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=5)
    filled(buf)
    while True:
        refs, stacks = buf.unvalued(3)
        if not refs:
            break
        buf.set_values(refs, value_fn(by_buffer)(stacks))
    whole = buf.pop_rollout()

    completed: list = []
    buf = RolloutBuffer(num_envs=2, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=5)
    filled(buf)
    refs, stacks = buf.unvalued(3)  # the first pass during collection, then the critic was busy
    buf.set_values(refs, value_fn(completed)(stacks))
    partial = buf.pop_rollout(partial_values=True)
    assert np.isnan(partial.values).sum() == 7 and not np.isnan(partial.values[:3, 0]).any()
    values = fill_missing_values(partial.values, partial.obs, value_fn(completed), 3)
    assert completed == by_buffer == [[0, 1, 2], [3, 4, 10], [11, 12, 13], [14]]
    np.testing.assert_array_equal(values, whole.values)
    assert np.isnan(partial.values).sum() == 7  # the rollout's own array is left as it was

    buf = RolloutBuffer(num_envs=2, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=5)
    filled(buf)
    assert buf.pop_rollout(partial_values=True).values is None  # none known: the update computes them all


def test_stale_versions_are_discarded_and_counted():
    buf = RolloutBuffer(num_envs=1, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=1)
    buf.set_version(3)
    buf.add_frame(0, 0, 0, "running", frame(1))
    buf.add_action(0, 0, 0, 2, -1.0, np.array([0.1]))  # made by version 2: stale
    buf.add_frame(0, 0, 1, "running", frame(2))
    assert not buf.ready and buf.counters["stale"] == 1
    buf.add_action(0, 0, 1, 3, -1.0, np.array([0.1]))
    buf.add_frame(0, 0, 2, "running", frame(3))
    assert buf.ready
    buf.set_version(4)  # a completed transition of version 3 is stale once version 4 is current
    assert not buf.ready and buf.counters["stale"] == 2


def test_late_action_completes_its_transition_after_later_frames_and_an_episode_end():
    # the action of (ep 0, t 1) comes after the frames t=2 (terminated), the next episode's t=0..3, and the
    # actions that follow it: a sample of the policy's stream held back while the simulator's went on
    buf = RolloutBuffer(num_envs=1, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=5)
    buf.add_frame(0, 0, 0, "running", frame(10))
    buf.add_action(0, 0, 0, 0, -1.0, np.array([0.0]))
    buf.add_frame(0, 0, 1, "running", frame(11))
    buf.add_frame(0, 0, 2, "terminated", frame(12))
    for t in range(4):
        buf.add_frame(0, 1, t, "running", frame(20 + t))
        if t < 3:
            buf.add_action(0, 1, t, 0, -2.0, np.array([float(t)]))
    assert buf.ready_counts() == [4]
    buf.add_action(0, 0, 1, 0, -1.1, np.array([0.9]))  # late
    assert buf.ready
    r = buf.pop_rollout()
    # transitions in completion order: (0, 0), (1, 0), (1, 1), (1, 2), then the late (0, 1)
    assert stack_values(r.obs[4, 0]) == [10, 11] and stack_values(r.next_obs[4, 0]) == [11, 12]
    assert r.terminated[:, 0].tolist() == [False, False, False, False, True]
    np.testing.assert_allclose(r.actions[:, 0, 0], [0.0, 0.0, 1.0, 2.0, 0.9])


def test_repeated_action_makes_no_second_transition():
    # the simulator republished a frame whose action was on its way; the policy answered it again, and the
    # copy reached the learner after the next frame had completed the transition
    buf = RolloutBuffer(num_envs=1, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=2)
    buf.add_frame(0, 0, 0, "running", frame(1))
    buf.add_action(0, 0, 0, 0, -1.0, np.array([0.5]))
    buf.add_frame(0, 0, 0, "running", frame(1))  # republished
    buf.add_frame(0, 0, 1, "running", frame(2))
    buf.add_action(0, 0, 0, 0, -1.0, np.array([0.5]))  # the same action again
    assert buf.ready_counts() == [1] and buf.counters["duplicate_actions"] == 1
    buf.add_action(0, 0, 1, 0, -1.0, np.array([0.6]))
    buf.add_frame(0, 0, 2, "running", frame(3))
    r = buf.pop_rollout()
    np.testing.assert_allclose(r.actions[:, 0, 0], [0.5, 0.6])


def test_missing_counts_leave_out_the_action_whose_next_frame_is_on_its_way():
    buf = RolloutBuffer(num_envs=1, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=2)
    assert buf.missing_counts() == [2]
    buf.add_frame(0, 0, 0, "running", frame(1))
    buf.add_action(0, 0, 0, 0, -1.0, np.array([0.0]))
    assert buf.missing_counts() == [1]  # the simulator steps on it: its transition will complete
    buf.add_frame(0, 0, 1, "running", frame(2))
    assert buf.missing_counts() == [1]
    buf.add_action(0, 0, 1, 0, -1.0, np.array([0.0]))
    assert buf.missing_counts() == [0]


def test_restarted_simulator_starts_a_fresh_history():
    buf = RolloutBuffer(num_envs=1, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=1)
    buf.add_frame(0, 3, 0, "running", frame(1))
    buf.add_frame(0, 3, 1, "running", frame(2))
    buf.add_frame(0, 0, 0, "running", frame(50))  # episode numbers start again: a new simulator process
    buf.add_action(0, 3, 0, 0, -1.0, np.array([0.0]))  # an action for the old process's frame
    assert buf.ready_counts() == [0]
    buf.add_action(0, 0, 0, 0, -1.0, np.array([0.0]))
    buf.add_frame(0, 0, 1, "running", frame(51))
    r = buf.pop_rollout()
    assert stack_values(r.obs[0, 0]) == [50, 50] and stack_values(r.next_obs[0, 0]) == [50, 51]


def test_env_joined_mid_episode_waits_for_the_next_start():
    buf = RolloutBuffer(num_envs=2, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=1)
    assert buf.unsynced_envs() == []  # no frame yet: the first one is on its way, no reset needed
    buf.add_frame(0, 0, 0, "running", frame(1))
    buf.add_frame(1, 5, 17, "running", frame(50))  # the learner never saw env 1's episode start
    buf.add_action(1, 5, 17, 0, -1.0, np.array([0.0]))
    buf.add_frame(1, 5, 18, "running", frame(51))
    assert buf.unsynced_envs() == [1] and buf.ready_counts() == [0, 0]
    buf.add_frame(1, 6, 0, "running", frame(60))  # after a reset request
    buf.add_action(1, 6, 0, 0, -1.0, np.array([0.0]))
    buf.add_frame(1, 6, 1, "running", frame(61))
    buf.add_action(0, 0, 0, 0, -1.0, np.array([0.0]))
    buf.add_frame(0, 0, 1, "running", frame(2))
    assert buf.unsynced_envs() == [] and buf.ready
    r = buf.pop_rollout()
    assert stack_values(r.obs[0, 1]) == [60, 60] and stack_values(r.next_obs[0, 1]) == [60, 61]


def test_lost_frame_desynchronises_until_next_episode():
    buf = RolloutBuffer(num_envs=1, k=2, frame_shape=SHAPE, action_dim=1, steps_per_env=1)
    buf.add_frame(0, 0, 0, "running", frame(1))
    buf.add_frame(0, 0, 2, "running", frame(3))  # t=1 never arrived: no faithful stack any more
    assert buf.unsynced_envs() == [0] and buf.counters["unsynced"] == 1


def test_learner_node_config_errors_name_the_field_and_the_fix():
    from rm_discriminator.node.config import LearnerNodeConfig

    with pytest.raises(ConfigError, match=r"invalid c_max 100: expected a multiple of num_envs=3"):
        LearnerNodeConfig(env_id="InvertedPendulum-v5", num_envs=3, c_max=100)
    with pytest.raises(ConfigError, match=r"reward_mode 'env' .* expected gail or constant"):
        LearnerNodeConfig(reward_mode="env")
    with pytest.raises(ConfigError, match=r"invalid variant 'x': expected one of baseline, rm-l-l"):
        LearnerNodeConfig(variant="x")
    with pytest.raises(ConfigError, match=r"invalid worker 2: expected 0 <= worker < world_size=2"):
        LearnerNodeConfig(worker=2, world_size=2)
    cfg = LearnerNodeConfig(num_envs=4, c_max=64)
    assert cfg.steps_per_env == 16 and cfg.rollout_steps == 64


def test_algo_section_takes_the_node_values():
    """The learner node's algo.* section gets variant, k, c_max, seed, ... from the node's own parameters (they are
    no options of the section) and is validated with them."""
    from rm_discriminator.core.config import LearnerConfig, PPOConfig
    from rm_discriminator.node.config import LearnerNodeConfig
    from rm_msgs_py.config import from_dict

    cfg = LearnerNodeConfig(
        env_id="InvertedPendulum-v5", c_max=64, steps=640, seed=3, algo=LearnerConfig(t_max=2),
        ppo=PPOConfig(minibatch_size=16),
    )  # fmt: skip
    assert (cfg.algo.c_max, cfg.algo.total_steps, cfg.algo.seed, cfg.algo.t_max) == (64, 640, 3, 2)
    assert cfg.ppo.minibatch_size == 16
    with pytest.raises(ConfigError, match=r"algo.c_max in the test: no option of section algo: it is set from "
                       r"the option c_max; set it there instead"):  # fmt: skip
        from_dict(LearnerNodeConfig, {"algo": {"c_max": 8}}, source="the test")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) ppo.nope"):
        from_dict(LearnerNodeConfig, {"ppo": {"nope": 1}})
    with pytest.raises(ConfigError, match=r"invalid algo.augment 'reward' with reward_mode 'constant'"):
        LearnerNodeConfig(reward_mode="constant", algo=LearnerConfig(augment="reward"))
    cfg = from_dict(LearnerNodeConfig, {"reward_mode": "constant", "algo": {"arch": "nature"}})
    assert (cfg.algo.arch, cfg.algo.reward_mode) == (
        "nature",
        "constant",
    )  # checked with the node's reward_mode


def test_metrics_rows_past_the_checkpoint_are_dropped_on_resume(tmp_path):
    """A run killed between a metrics row and its checkpoint resumes from the checkpoint: the rows after it
    (and a torn last line) go, so the resumed run writes each iteration once."""
    import csv
    import json

    from rm_discriminator.node.learner_node import MetricsLog

    rows = [{"charts/iteration": i, "charts/global_step": 32 * i, "losses/x": i / 10} for i in range(1, 6)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"charts/itera')
    log = MetricsLog(tmp_path, keep_until_iteration=3)
    try:
        assert log.rows == rows[:3]
        log.append({"charts/iteration": 4, "charts/global_step": 128, "losses/x": 4.5})
    finally:
        log.close()
    kept = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["charts/iteration"] for r in kept] == [1, 2, 3, 4] and kept[-1]["losses/x"] == 4.5
    with open(tmp_path / "metrics.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [r["charts/iteration"] for r in table] == ["1", "2", "3", "4"] and table[-1]["losses/x"] == "4.5"
