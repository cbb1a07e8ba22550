"""benchmarks/episode_terms.py: a checkpoint's final evaluation replayed, term by term."""

import importlib.util
import json

import numpy as np
import pytest
import tyro
from conftest import ROOT, run_script, train_in_process

import trpo_unimodal as trpo

spec = importlib.util.spec_from_file_location("episode_terms", ROOT / "benchmarks" / "episode_terms.py")
episode_terms = importlib.util.module_from_spec(spec)
spec.loader.exec_module(episode_terms)

# 2 iterations of 64 steps; a final evaluation of 2 episodes, saved at the end
TINY = dict(env_id="Ant-v4", num_steps=64, total_timesteps=128, eval_every=0, final_eval_episodes=2, save_model=True)


def test_the_replay_is_the_final_evaluation_and_its_terms_add_up(tmp_path):
    summary = train_in_process(trpo, tmp_path, policy="unimodal", **TINY)
    label, rows = episode_terms.episode_terms(str(tmp_path / "run" / "checkpoint.pt"), episodes=2)
    assert label == "trpo Ant-v4 unimodal s1 at 128"
    assert np.mean([row["return"] for row in rows]) == pytest.approx(summary["final_eval_mean"], abs=1e-9)
    for row in rows:  # Ant-v4's reward: forward progress + control cost + the alive bonus, nothing else
        assert set(row) == {"return", "length", "forward", "ctrl", "survive", "action_std"}
        # the head starts centred (rate 5.5, tau 2.5, K 11: std 0.533) and 2 small steps barely move it
        assert row["action_std"] == pytest.approx(0.533, abs=0.02)
        assert row["forward"] + row["ctrl"] + row["survive"] == pytest.approx(row["return"], rel=1e-9, abs=1e-9)
        assert row["survive"] == row["length"]  # 1 per step alive


def test_a_file_that_is_not_a_checkpoint_is_one_line(tmp_path):
    (tmp_path / "notes.pt").write_bytes(b"not a checkpoint")
    result = run_script("benchmarks/episode_terms.py", str(tmp_path / "notes.pt"), check=False)
    assert result.returncode != 0 and result.stderr.strip().splitlines()[-1].startswith("error: ")


def test_sampled_actions_replay_the_same_episodes_each_time_and_differ_from_the_modal_ones(tmp_path):
    train_in_process(trpo, tmp_path, policy="unimodal", **TINY)
    path = str(tmp_path / "run" / "checkpoint.pt")
    label, sampled = episode_terms.episode_terms(path, episodes=2, sampled=True)
    assert label == "trpo Ant-v4 unimodal s1 at 128 (sampled actions)"
    assert episode_terms.episode_terms(path, episodes=2, sampled=True)[1] == sampled  # seeded per episode
    assert episode_terms.episode_terms(path, episodes=2)[1] != sampled


def test_each_replay_is_written_as_a_record_with_the_command_that_reruns_it(tmp_path, monkeypatch):
    train_in_process(trpo, tmp_path, policy="unimodal", **TINY)
    monkeypatch.setattr(episode_terms, "REPLAYS", tmp_path / "replays")
    path = str(tmp_path / "run" / "checkpoint.pt")
    episode_terms.main(episode_terms.Args([path], episodes=2, sampled=True))
    replay = json.loads((tmp_path / "replays" / "run__sampled.json").read_text())  # named by the run's folder
    assert (replay["label"], replay["episodes"]) == episode_terms.episode_terms(path, episodes=2, sampled=True)
    assert [row["length"] for row in replay["episodes"]] and {"return", "ctrl"} <= set(replay["episodes"][0])
    python, script, *arguments = replay["command"].split()
    assert (python, script) == ("python", "benchmarks/episode_terms.py")
    assert tyro.cli(episode_terms.Args, args=arguments) == episode_terms.Args([path], episodes=2, sampled=True)


def test_the_printed_action_std_is_a_mean_over_every_state_of_the_replay(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(episode_terms, "REPLAYS", tmp_path / "replays")
    rows = [{"action_std": 0.2, "length": 30.0}, {"action_std": 0.5, "length": 10.0}]  # per state: 0.275
    monkeypatch.setattr(episode_terms, "episode_terms", lambda path, episodes, sampled: ("label", rows))
    episode_terms.main(episode_terms.Args([str(tmp_path / "run" / "checkpoint.pt")]))
    assert "label: action_std 0.275, length 20.0" in capsys.readouterr().out  # 0.350 if per episode
