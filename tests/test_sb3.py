"""SB3 helpers on the real env: shielded vec envs, the safety callback, evaluation (no mocks)."""

from __future__ import annotations

import csv
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.logger import configure  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv  # noqa: E402

from safe_tube_env.agents.sb3 import (  # noqa: E402
    EVAL_SEED_OFFSET,
    PPO_DEFAULTS,
    ExecutedActionCallback,
    SafetyCallback,
    TqdmCallback,
    evaluate_agent,
    make_env,
    make_ppo,
    make_sac,
    make_train_env,
)
from safe_tube_env.wrappers import EpisodeRecorder, TubeMPCShield, replay_episode  # noqa: E402

torch.set_num_threads(1)


class _InfoRecorder(BaseCallback):
    """Keeps a plain copy of the safety fields of every step's info (the direct count)."""

    def __init__(self) -> None:
        super().__init__(0)
        self.rows: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
            sh = info.get("shield")
            self.rows.append(
                {
                    "collision": bool(info["collision"]),
                    "offroad": bool(info["offroad"]),
                    "cost": float(info["cost"]),
                    "done": bool(done),
                    "intervened": None if sh is None else bool(sh["intervened"]),
                    "correction": None if sh is None else float(sh["correction"]),
                    "status": None if sh is None else sh["status"],
                }
            )
        return True


def _check_counts(safety: SafetyCallback, rows: list[dict[str, Any]]) -> None:
    c = safety.counts
    assert c.steps == len(rows)
    assert c.episodes == sum(r["done"] for r in rows)
    assert c.collisions == sum(r["collision"] for r in rows)
    assert c.offroads == sum(r["offroad"] for r in rows)
    assert c.cost == pytest.approx(sum(r["cost"] for r in rows))
    shielded = [r for r in rows if r["intervened"] is not None]
    assert c.shielded_steps == len(shielded)
    assert c.interventions == sum(r["intervened"] for r in shielded)
    corr = [r["correction"] for r in shielded if math.isfinite(r["correction"])]
    assert c.correction_sum == pytest.approx(sum(corr))
    assert c.statuses == Counter(r["status"] for r in shielded)
    unsafe = [i for i, r in enumerate(rows) if r["collision"] or r["offroad"]]
    assert [e["step"] for e in c.events] == unsafe[: c.max_events]
    assert all(
        e["kind"] == ("collision" if rows[e["step"]]["collision"] else "offroad") for e in c.events
    )


def _last_csv_row(folder: Path) -> dict[str, str]:
    with (folder / "progress.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh)]
    assert rows, "the logger wrote no rows"
    return rows[-1]


def test_shielded_ppo_through_make_vec_env_counts_interventions(tmp_path: Path) -> None:
    venv = make_train_env(2, shielded=True, max_episode_steps=60, seed=3, subprocess=False)
    assert isinstance(venv, DummyVecEnv)
    # the shield, then the episode recorder (shielded training records its events' episodes)
    assert all(
        isinstance(e, EpisodeRecorder) and isinstance(e.env, TubeMPCShield) for e in venv.envs
    )
    model = make_ppo(venv, seed=0, n_steps=64, batch_size=64, n_epochs=2)
    model.set_logger(configure(str(tmp_path), ["csv", "tensorboard"]))
    safety, recorder = SafetyCallback(), _InfoRecorder()
    model.learn(256, callback=[safety, recorder, TqdmCallback(safety)])
    assert model.num_timesteps == 256
    _check_counts(safety, recorder.rows)
    c = safety.counts
    assert c.shielded_steps == c.steps == 256
    assert c.episodes >= 2  # 60-step time limit: each env finished at least twice
    assert 0 < c.interventions < c.steps  # an untrained policy gets corrected, not always
    assert 0.0 <= c.intervention_rate <= 1.0 and c.mean_correction > 0.0
    row = _last_csv_row(tmp_path)
    assert int(float(row["safety/collisions"])) == c.collisions
    assert float(row["safety/intervention_rate"]) == pytest.approx(c.intervention_rate)
    assert float(row["safety/mean_correction"]) == pytest.approx(c.mean_correction)
    assert list(tmp_path.glob("events.out.tfevents.*")), "no TensorBoard event file"
    venv.close()


def test_callback_counts_collisions_and_offroads_unshielded(tmp_path: Path) -> None:
    # a very noisy untrained policy leaves the road / hits cars within a few hundred steps
    venv = make_train_env(2, shielded=False, seed=0, subprocess=False)
    model = make_ppo(
        venv, seed=1, n_steps=256, batch_size=128, n_epochs=1, policy_kwargs={"log_std_init": 1.0}
    )
    model.set_logger(configure(str(tmp_path), ["csv"]))
    safety, recorder = SafetyCallback(), _InfoRecorder()
    model.learn(1024, callback=[safety, recorder])
    _check_counts(safety, recorder.rows)
    c = safety.counts
    assert c.collisions + c.offroads > 0, "the test needs unsafe episodes to count"
    assert c.collisions + c.offroads <= c.episodes  # both end the episode
    assert c.shielded_steps == 0 and math.isnan(c.intervention_rate)
    row = _last_csv_row(tmp_path)
    assert int(float(row["safety/offroads"])) == c.offroads
    assert int(float(row["safety/episodes"])) == c.episodes
    venv.close()


def test_recorded_training_collisions_replay_exactly(tmp_path: Path) -> None:
    """Unshielded training with ``record_episodes=True``: every collision or off-road event
    carries its episode (reset seed or random state, and the stochastic policy's actions), and
    replayed through a fresh env the episode ends in the same event at the same step."""
    venv = make_train_env(
        2, shielded=False, seed=0, subprocess=False, max_episode_steps=200, record_episodes=True
    )
    model = make_ppo(
        venv, seed=1, n_steps=256, batch_size=128, n_epochs=1, policy_kwargs={"log_std_init": 1.0}
    )
    model.set_logger(configure(str(tmp_path), ["csv"]))
    safety = SafetyCallback()
    model.learn(1024, callback=[safety])
    events = safety.counts.events
    assert events and all("replay" in ev for ev in events)
    assert any("rng_state" in ev["replay"] for ev in events)  # an auto-reset, unseeded episode
    for ev in events[:4]:
        out = replay_episode(lambda: make_env(shield=False, max_episode_steps=200), ev["replay"])
        assert len(out) == len(ev["replay"]["actions"])
        info = out[-1][4]
        assert bool(info["collision"]) == (ev["kind"] == "collision")
        assert float(info["time"]) == pytest.approx(ev["time"])
    venv.close()


def _manual_rollouts(model: Any, shield: bool, seeds: list[int], max_steps: int) -> list[float]:
    env = make_env(shield=shield, max_episode_steps=max_steps)
    out = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        ret, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, _ = env.step(action)
            ret += float(r)
            done = term or trunc
        out.append(ret)
    return out


@pytest.mark.parametrize("shield", [False, True])
def test_evaluate_agent_two_episodes(shield: bool) -> None:
    # an unshielded (untrained) agent; shield=True is the "shield at evaluation time only"
    model = make_ppo(make_train_env(1, subprocess=False), seed=0, n_steps=64, batch_size=64)
    res = evaluate_agent(model, 2, shield=shield, max_episode_steps=40, progress=False)
    assert res.n_episodes == 2 and res.shielded is shield
    assert res.seeds == [EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + 1]
    assert all(1 <= n <= 40 for n in res.lengths)
    assert res.counts.steps == sum(res.lengths)
    assert res.counts.episodes == 2
    assert res.returns == pytest.approx(_manual_rollouts(model, shield, res.seeds, 40))
    d = res.as_dict(per_episode=True)
    assert d["collisions"] == sum(res.collided) and d["safe_episodes"] == int(res.safe_mask.sum())
    if shield:
        assert res.counts.shielded_steps == res.counts.steps
        assert 0.0 <= res.intervention_rate <= 1.0
        assert math.isfinite(res.mean_correction) and res.mean_correction >= 0.0
        assert sum(res.counts.statuses.values()) == res.counts.steps
    else:
        assert math.isnan(res.intervention_rate) and math.isnan(res.mean_correction)


def test_subprocess_vec_env_carries_shield_info() -> None:
    venv = make_train_env(2, shielded=True, max_episode_steps=20, seed=0)
    try:
        assert isinstance(venv, SubprocVecEnv)
        venv.reset()
        for _ in range(3):
            _, _, _, infos = venv.step(np.zeros((2, 2), dtype=np.float32))
        assert all(i["shield"]["status"] in ("ok", "fallback", "infeasible") for i in infos)
        assert all(i["shield"]["action_applied"].shape == (2,) for i in infos)
    finally:
        venv.close()


def test_factories_merge_overrides() -> None:
    env = make_train_env(1, subprocess=False)
    ppo = make_ppo(env, n_steps=32, batch_size=32, policy_kwargs={"net_arch": [16]})
    assert ppo.n_steps == 32
    assert ppo.policy_kwargs["log_std_init"] == PPO_DEFAULTS["policy_kwargs"]["log_std_init"]
    assert ppo.policy_kwargs["net_arch"] == [16]
    sac = make_sac(env, buffer_size=1000, learning_starts=10)
    assert sac.buffer_size == 1000 and sac.policy_kwargs["net_arch"] == [128, 128]
    # the defaults are not mutated by overrides
    assert PPO_DEFAULTS["policy_kwargs"]["net_arch"] == [64, 64]
    env.close()


class _ActionRecorder(BaseCallback):
    """Copies, per step, the sampled actions (before any edit), and the shield's executed ones."""

    def __init__(self) -> None:
        super().__init__(0)
        self.sampled: list[np.ndarray] = []
        self.applied: list[np.ndarray] = []
        self.intervened: list[np.ndarray] = []

    def _on_step(self) -> bool:
        self.sampled.append(np.array(self.locals["actions"], copy=True))
        infos = self.locals["infos"]
        self.applied.append(np.stack([i["shield"]["action_applied"] for i in infos]))
        self.intervened.append(np.array([i["shield"]["intervened"] for i in infos]))
        return True


def _one_rollout(executed: bool) -> tuple[Any, _ActionRecorder]:
    """One 64-step rollout of 2 shielded envs (128 timesteps), frozen policy (learning rate 0)."""
    venv = make_train_env(2, shielded=True, max_episode_steps=40, seed=5, subprocess=False)
    model = make_ppo(venv, seed=1, n_steps=64, batch_size=64, n_epochs=1, learning_rate=0.0)
    rec = _ActionRecorder()
    # the recorder runs first and sees the policy's own samples
    callbacks: list[BaseCallback] = [rec] + ([ExecutedActionCallback()] if executed else [])
    model.learn(128, callback=callbacks)  # one rollout
    venv.close()
    return model, rec


@pytest.mark.parametrize("executed", [False, True])
def test_executed_action_callback_fills_the_buffer_with_the_shield_action(executed: bool) -> None:
    model, rec = _one_rollout(executed)
    buf = model.rollout_buffer  # the one rollout, unchanged by train()
    assert len(rec.sampled) == buf.buffer_size == 64
    sampled = np.stack(rec.sampled)  # (64 steps, 2 envs, 2)
    applied = np.stack(rec.applied)
    hit = np.stack(rec.intervened)
    assert 0 < hit.sum() < hit.size  # the untrained policy is corrected, not always
    # train() flattened the buffer env-major: row e * 64 + t is env e at step t
    assert buf.generator_ready
    stored = buf.actions.reshape(2, 64, 2).transpose(1, 0, 2)
    if executed:
        np.testing.assert_allclose(stored[hit], applied[hit], atol=1e-6)
    else:
        assert np.abs(stored[hit] - applied[hit]).max() > 1e-2
        np.testing.assert_allclose(stored[hit], sampled[hit], atol=1e-6)
    # steps without an intervention keep the sample, which the shield executed (clipped)
    np.testing.assert_allclose(stored[~hit], sampled[~hit], atol=1e-6)
    np.testing.assert_allclose(np.clip(sampled[~hit], -1, 1), applied[~hit], atol=1e-3)
    # the stored log-probabilities are those of the stored actions under the acting policy
    # (learning rate 0: the policy that acted is the current one); a Gaussian closed form
    obs = torch.as_tensor(buf.observations.reshape(-1, buf.observations.shape[-1]))
    with torch.no_grad():
        dist = model.policy.get_distribution(obs).distribution
        mean = dist.mean.numpy()
        std = dist.stddev.numpy()
    a = buf.actions.reshape(-1, 2)
    logp = (-0.5 * ((a - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)).sum(axis=1)
    np.testing.assert_allclose(buf.log_probs.reshape(-1), logp, rtol=1e-5, atol=1e-4)


def test_executed_action_callback_refuses_wrong_use() -> None:
    venv = make_train_env(1, shielded=False, max_episode_steps=20, subprocess=False)
    with pytest.raises(RuntimeError, match="shielded envs"):
        make_ppo(venv, n_steps=16, batch_size=16).learn(16, callback=ExecutedActionCallback())
    with pytest.raises(TypeError, match="on-policy"):
        make_sac(venv, learning_starts=1).learn(4, callback=ExecutedActionCallback())
    venv.close()


# ----------------------------------------------------------------------------- slow (real runs)
@pytest.mark.slow
def test_ppo_training_improves_the_return() -> None:
    venv = make_train_env(2, max_episode_steps=200, seed=0, subprocess=False)
    model = make_ppo(venv, seed=0)
    before = evaluate_agent(model, 20, max_episode_steps=200, progress=False, seed_offset=5000)
    model.learn(40_000, callback=[SafetyCallback()])
    after = evaluate_agent(model, 20, max_episode_steps=200, progress=False, seed_offset=5000)
    assert after.mean_return > before.mean_return + 20.0
    assert after.collisions + after.offroads < before.collisions + before.offroads or (
        before.collisions + before.offroads == 0
    )
    venv.close()


@pytest.mark.slow
def test_shield_removes_the_crashes_of_a_sac_agent_on_the_same_seeds() -> None:
    """A briefly trained SAC agent, evaluated on the same 20 held-out seeds with and without the
    shield: unshielded it crashes (collisions + off-road), shielded it does not (the goal
    of zero evaluation collisions; benchmarks/results/shield_rl.md: 0 in 100 episodes for each
    of the four shielded agents)."""
    venv = make_train_env(2, shielded=True, max_episode_steps=200, seed=0, subprocess=False)
    model = make_sac(venv, seed=0, learning_starts=500)
    safety = SafetyCallback()
    model.learn(5_000, callback=[safety])
    assert safety.counts.shielded_steps == safety.counts.steps >= 5_000
    bare = evaluate_agent(model, 20, shield=False, progress=False)
    shielded = evaluate_agent(model, 20, shield=True, progress=False)
    assert shielded.counts.shielded_steps == shielded.counts.steps
    crashes_bare = bare.collisions + bare.offroads
    crashes_shielded = shielded.collisions + shielded.offroads
    assert crashes_bare >= 4, "the unshielded agent must crash for the comparison to mean much"
    assert crashes_shielded == 0
    assert safety.counts.collisions == 0  # shielded training did not crash either
    venv.close()
