"""ppo_unimodal.py end to end on tiny budgets, and the core and plumbing it shares with TRPO and ACKTR:
logs, resume, signals, checkpoints, one-line errors, the non-finite guard; then learning (slow)."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import HEAD_TAGS, ROOT, assert_one_line_error, run_script, tensorboard_scalars, train_in_process

import ppo_unimodal as ppo

# 2 iterations of 64 steps, minibatches of 16, no periodic evaluation
TINY = dict(env_id="Hopper-v4", num_steps=64, total_timesteps=128, num_minibatches=4, update_epochs=2,
            eval_every=0, final_eval_episodes=1)  # fmt: skip
HEAD_RUNS = [(policy, "poisson") for policy in HEAD_TAGS]  # every --policy
HEAD_RUNS += [("unimodal", "paper"), ("unimodal", "released")]


@pytest.mark.parametrize(("policy", "variant"), HEAD_RUNS, ids=[f"{p}-{v}" for p, v in HEAD_RUNS])
def test_every_head_runs_and_logs(tmp_path, policy, variant):
    settings = TINY | dict(policy=policy, unimodal_variant=variant, eval_every=1, eval_episodes=1)
    summary = train_in_process(ppo, tmp_path, **settings)
    assert summary["global_step"] == 128 and summary["device"] == "cpu" and np.isfinite(summary["final_eval_mean"])
    tags = set(tensorboard_scalars(tmp_path / "run"))
    expected = {"charts/episodic_return", "charts/SPS", "charts/learning_rate", "losses/value_loss", "losses/approx_kl",
                "losses/policy_loss", "losses/entropy", "losses/clipfrac", "losses/explained_variance",
                "eval/episodic_return"}  # fmt: skip
    assert expected <= tags, expected - tags
    assert HEAD_TAGS[policy] <= tags, HEAD_TAGS[policy] - tags


def test_a_time_limit_bootstraps_the_value_of_the_final_observation(monkeypatch):
    """r_T + gamma V(s_T) at a truncation, with the chain cut there; a termination gets r_T alone."""
    make = gym.make
    monkeypatch.setattr(gym, "make", lambda env_id, **kwargs: make(env_id, max_episode_steps=5, **kwargs))
    args = ppo.Args(env_id="Pendulum-v1", policy="gaussian", num_envs=2, hidden_size=8, value_hidden_size=8)
    envs, agent = ppo.make_vector_env(args), ppo.Agent(3, 1, args)
    with torch.no_grad():  # V(s) = 3 everywhere
        agent.critic[-1].weight.zero_()
        agent.critic[-1].bias.fill_(3.0)
    normalizer = ppo.Normalizer(3, 2, gamma=0.9)
    normalizer.reward = lambda reward, episode_end: reward.astype(np.float32)  # raw rewards, to compare
    obs = torch.as_tensor(normalizer.observation(envs.reset(seed=0)[0], update=True))
    rollout, episodes = ppo.collect_rollout(agent, envs, normalizer, obs, num_steps=12, gamma=0.9)
    assert rollout.episode_ends[:, 0].tolist() == [0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0]
    assert len(episodes) == 4 and all(length == 5 for _, length in episodes)
    first_return = episodes[0][0]  # the raw return of env 0's first episode, from the wrapper
    assert rollout.rewards[:5, 0].sum().item() == pytest.approx(first_return + 0.9 * 3.0, rel=1e-5)


def test_v5_ids_run(tmp_path):
    assert train_in_process(ppo, tmp_path, **TINY | dict(env_id="Hopper-v5"))["global_step"] == 128


def test_same_seed_same_run(tmp_path):
    weights = []
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        train_in_process(ppo, tmp_path, name, seed=seed, save_model=True, **TINY)
        weights.append(torch.load(tmp_path / name / "checkpoint.pt", weights_only=False)["agent"])
    assert all(torch.equal(weights[0][key], weights[1][key]) for key in weights[0])
    assert not all(torch.equal(weights[0][key], weights[2][key]) for key in weights[0])


def test_resume_continues_from_the_saved_state(tmp_path, monkeypatch):
    """A resumed run starts from the saved weights, normalizer and optimizer state at the saved
    step, keeps checkpointing without --save-model, reaches its budget, and its final
    checkpoint and summary.json agree on the step; its wall time counts the time before the
    resume, its steps/s only the steps after it."""
    train_in_process(ppo, tmp_path, save_model=True, **TINY)
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    saved = torch.load(checkpoint, weights_only=False)
    assert (saved["iteration"], saved["global_step"]) == (2, 128) and saved["wall_seconds"] > 0
    saved["wall_seconds"] = 1000.0  # as if the first part had run for 1000 s
    torch.save(saved, checkpoint)
    seen = {}

    def first_rollout(agent, envs, normalizer, obs, num_steps, gamma):
        seen.setdefault("agent", {k: v.clone() for k, v in agent.state_dict().items()})
        seen.setdefault("obs_count", normalizer.obs_stats.count)
        return collect_rollout(agent, envs, normalizer, obs, num_steps, gamma)

    def first_end(run, batch, episodes, scalars, iteration, global_step):
        seen.setdefault("iteration", iteration)
        seen.setdefault("adam_steps", float(run.algorithm_state()["optimizer"]["state"][0]["step"]))
        return end_iteration(run, batch, episodes, scalars, iteration, global_step)

    collect_rollout, end_iteration = ppo.collect_rollout, ppo.end_iteration
    monkeypatch.setattr(ppo, "collect_rollout", first_rollout)
    monkeypatch.setattr(ppo, "end_iteration", first_end)
    summary = train_in_process(ppo, tmp_path, resume=str(checkpoint), **TINY | dict(total_timesteps=256))
    assert all(torch.equal(seen["agent"][key], value) for key, value in saved["agent"].items())
    assert seen["obs_count"] == saved["normalizer"]["obs"]["count"] + 1  # + the fresh episode's first observation
    assert seen["iteration"] == 3 and seen["adam_steps"] == float(saved["algorithm_state"]["optimizer"]["state"][0]["step"]) + 8  # fmt: skip
    final = torch.load(checkpoint, weights_only=False)
    assert summary["global_step"] == final["global_step"] == 256 and final["iteration"] == 4
    assert 1000 < final["wall_seconds"] <= summary["wall_time_seconds"] and summary["steps_per_second"] > 128 / 1000


def test_resume_purges_the_logs_after_the_saved_step(tmp_path, monkeypatch):
    """A run that dies after its last save logs those iterations again on resume: once, not twice."""
    monkeypatch.setattr(ppo, "finish_run", lambda *args: (_ for _ in ()).throw(RuntimeError("crash")))
    with pytest.raises(RuntimeError, match="crash"):
        train_in_process(ppo, tmp_path, save_model=True, save_every=2, **TINY | dict(total_timesteps=192))
    monkeypatch.undo()
    train_in_process(ppo, tmp_path, resume=str(tmp_path / "run" / "checkpoint.pt"), **TINY | dict(total_timesteps=256))
    steps = [step for step, _ in tensorboard_scalars(tmp_path / "run")["charts/SPS"]]
    assert steps == [64, 128, 192, 256]


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_signal_saves_a_checkpoint_that_loads(tmp_path, signum):
    command = [sys.executable, str(ROOT / "ppo_unimodal.py"), "--output-dir", str(tmp_path), "--run-name", "run",
               "--num-steps", "64", "--num-minibatches", "4", "--total-timesteps", "64000", "--eval-every", "0"]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in process.stdout:  # wait for the first finished iteration, then signal
        if line.startswith("iter"):
            process.send_signal(signum)
            break
    stdout, _ = process.communicate(timeout=120)
    assert process.returncode == 128 + signum
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    assert f"--run-name run --num-steps 64 --num-minibatches 4 --total-timesteps 64000 --eval-every 0 --resume {checkpoint}" in stdout  # fmt: skip
    result = run_script("ppo_unimodal.py", "--eval-checkpoint", str(checkpoint), "--final-eval-episodes", "1")
    assert "Hopper-v4 unimodal after" in result.stdout


@pytest.mark.parametrize("where", ["last iteration", "final evaluation", "final evaluation, twice"])
def test_a_run_stopped_at_its_end_is_finished_by_its_resume(tmp_path, monkeypatch, capsys, where):
    """SIGTERM in the last iteration, or in the middle of the final evaluation (once, or again while it
    saves, as SLURM signals every process of a job): the run stops with a checkpoint at its last step
    and no summary.json; resumed with the same budget it evaluates and writes its summary (the returns
    of a run never stopped), and resumed once more it says it is finished."""
    whole = train_in_process(ppo, tmp_path, "whole", **TINY | dict(final_eval_episodes=2))
    end_iteration, evaluate, save_checkpoint = ppo.end_iteration, ppo.evaluate, ppo.save_checkpoint

    def saved_while_signalled_again(run, iteration, global_step):
        os.kill(os.getpid(), signal.SIGTERM)
        save_checkpoint(run, iteration, global_step)

    def last_iteration_signalled(run, batch, episodes, scalars, iteration, global_step):
        if iteration == run.num_iterations:
            os.kill(os.getpid(), signal.SIGTERM)
        end_iteration(run, batch, episodes, scalars, iteration, global_step)

    def evaluation_signalled(agent, normalizer, env, episodes, seed):  # after its first episode
        evaluate(agent, normalizer, env, 1, seed)
        os.kill(os.getpid(), signal.SIGTERM)
        return evaluate(agent, normalizer, env, episodes, seed)

    if where == "last iteration":
        monkeypatch.setattr(ppo, "end_iteration", last_iteration_signalled)
    else:
        monkeypatch.setattr(ppo, "evaluate", evaluation_signalled)
    if where.endswith("twice"):
        monkeypatch.setattr(ppo, "save_checkpoint", saved_while_signalled_again)
    with pytest.raises(SystemExit) as stop:
        train_in_process(ppo, tmp_path, **TINY | dict(final_eval_episodes=2))
    monkeypatch.undo()
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    assert stop.value.code == 128 + signal.SIGTERM and f"--resume {checkpoint}" in capsys.readouterr().out
    assert torch.load(checkpoint, weights_only=False)["global_step"] == 128
    assert not (tmp_path / "run" / "summary.json").exists()
    summary = train_in_process(ppo, tmp_path, resume=str(checkpoint), **TINY | dict(final_eval_episodes=2))
    assert summary["global_step"] == 128 and summary["final_eval_returns"] == whole["final_eval_returns"]
    with pytest.raises(ppo.UsageError, match="is finished at step 128: to train on, give a --total-timesteps beyond"):
        train_in_process(ppo, tmp_path, resume=str(checkpoint), **TINY)


def test_a_run_folder_is_written_only_by_its_own_run(tmp_path):
    """--run-name of a folder that holds a run (checkpoint, summary or logs) is refused before anything
    is written, also for the resume of another run; its own resume continues in it."""
    train_in_process(ppo, tmp_path, "done", save_model=True, **TINY)
    train_in_process(ppo, tmp_path, "other", save_model=True, **TINY)
    (tmp_path / "crashed").mkdir()
    (tmp_path / "crashed" / "events.out.tfevents.1.host").write_bytes(b"")  # a run killed before its first save
    files = {path: path.read_bytes() for path in tmp_path.rglob("*") if path.is_file()}
    done = str(tmp_path / "done" / "checkpoint.pt")
    for name, resume in [("done", None), ("crashed", None), ("other", done)]:
        with pytest.raises(ppo.UsageError, match=f"the run folder '{tmp_path / name}' holds a run: give another"):
            ppo.train(
                ppo.Args(**TINY | dict(total_timesteps=256), output_dir=str(tmp_path), run_name=name, resume=resume)
            )
    assert {path: path.read_bytes() for path in tmp_path.rglob("*") if path.is_file()} == files
    (tmp_path / "fresh").mkdir()
    (tmp_path / "fresh" / "slurm.out").write_text("")  # not a run's file
    assert train_in_process(ppo, tmp_path, "fresh", **TINY)["global_step"] == 128
    assert (
        train_in_process(ppo, tmp_path, "done", resume=done, **TINY | dict(total_timesteps=256))["global_step"] == 256
    )


def test_a_run_folder_that_cannot_be_written_is_one_line(tmp_path, monkeypatch):
    """As on a read-only file system (where even root cannot write): one line, not a TensorBoard traceback."""
    train_in_process(ppo, tmp_path, save_model=True, **TINY)
    access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: access(path, mode) and not str(path).endswith("run"))
    with pytest.raises(ppo.UsageError, match=f"cannot write to the run folder '{tmp_path / 'run'}'"):
        train_in_process(
            ppo, tmp_path, resume=str(tmp_path / "run" / "checkpoint.pt"), **TINY | dict(total_timesteps=256)
        )


def test_a_resumed_run_stays_in_its_folder(tmp_path):
    """--resume with an --output-dir other than its folder's is refused (it would go unused); the same one,
    or --run-name with it (a new folder there), is taken."""
    train_in_process(ppo, tmp_path, save_model=True, **TINY)
    checkpoint = str(tmp_path / "run" / "checkpoint.pt")

    def resumed(output_dir, run_name=None):
        argv = ["--resume", checkpoint, "--output-dir", str(output_dir)] + (
            ["--run-name", run_name] if run_name else []
        )
        args = ppo.Args(resume=checkpoint, output_dir=str(output_dir), run_name=run_name)
        return ppo.saved_settings(args, argv, checkpoint, ppo.MAY_CHANGE_ON_RESUME)

    with pytest.raises(ppo.UsageError, match="a resumed run stays in its folder, not --output-dir"):
        resumed(tmp_path / "elsewhere")
    assert resumed(tmp_path).num_steps == 64 and resumed(tmp_path / "elsewhere", "new").num_steps == 64


def test_eval_checkpoint_only_evaluates(tmp_path, capsys):
    train_in_process(ppo, tmp_path, save_model=True, **TINY)
    ppo.evaluate_checkpoint(ppo.Args(eval_checkpoint=str(tmp_path / "run" / "checkpoint.pt"), final_eval_episodes=2))
    assert "Hopper-v4 unimodal after 128 steps: eval return" in capsys.readouterr().out


def test_eval_checkpoint_checks_its_arguments(tmp_path):
    """--final-eval-episodes 0 is refused, and so is a setting given that differs from the checkpoint's."""
    train_in_process(ppo, tmp_path, save_model=True, **TINY)
    checkpoint = str(tmp_path / "run" / "checkpoint.pt")
    with pytest.raises(ppo.UsageError, match=re.escape("--final-eval-episodes must be positive (got 0)")):
        ppo.evaluate_checkpoint(ppo.Args(eval_checkpoint=checkpoint, final_eval_episodes=0))
    for flag, value, saved in [("--env-id", "Walker2d-v4", "Hopper-v4"), ("--policy", "gaussian", "unimodal")]:
        args = ppo.Args(eval_checkpoint=checkpoint, **{flag[2:].replace("-", "_"): value})
        with pytest.raises(
            ppo.UsageError, match=re.escape(f"keeps its own settings; it was saved with {flag} {saved}")
        ):
            ppo.evaluate_checkpoint(args, ["--eval-checkpoint", checkpoint, flag, value])


@pytest.mark.parametrize(
    ("cli_args", "fragment"),
    [
        (["--eval-checkpoint", ""], "cannot read checkpoint ''"),
        (["--resume", ""], "cannot read checkpoint ''"),
        (["--env-id", "Hopper-v3"], "use Hopper-v4"),
    ],
)
def test_what_trained_a_fresh_run_or_ended_in_a_traceback_is_one_line(tmp_path, cli_args, fragment):
    result = run_script("ppo_unimodal.py", *cli_args, "--output-dir", str(tmp_path), check=False)
    assert_one_line_error(result, fragment)
    assert not any(tmp_path.iterdir())


def test_an_id_whose_package_is_missing_is_one_line(tmp_path):
    gym.register("NeedsAMissingPackage-v0", entry_point="no_such_package.envs:Env")
    try:
        with pytest.raises(ppo.UsageError, match="'NeedsAMissingPackage-v0': No module named 'no_such_package'"):
            ppo.train(ppo.Args(**TINY | dict(env_id="NeedsAMissingPackage-v0", output_dir=str(tmp_path))))
    finally:
        del gym.registry["NeedsAMissingPackage-v0"]


def test_cuda_without_a_device_says_so_and_records_the_cpu(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    summary = train_in_process(ppo, tmp_path, cuda=True, **TINY)
    assert "no CUDA device is available" in capsys.readouterr().out and summary["device"] == "cpu"


@pytest.mark.parametrize(
    ("settings", "fragment"),
    [
        ({"learning_rate": float("nan")}, "--learning-rate must be a finite number"),
        ({"learning_rate": 0.0}, "--learning-rate must be positive"),
        ({"save_model": True, "save_every": 0}, "--save-every must be positive"),
        ({"torch_threads": 0}, "--torch-threads must be positive"),
        ({"final_eval_episodes": 0}, "--final-eval-episodes must be positive"),
        ({"hidden_size": 0}, "--hidden-size must be positive"),
        ({"num_minibatches": 64}, "minibatches of at least 2 samples"),
        ({"num_minibatches": 5}, "must divide the rollout"),
        ({"total_timesteps": 10}, "a rollout (64 steps) must have at least 2 and at most --total-timesteps"),
        ({"eval_every": -1}, "--eval-every must not be negative"),
        ({"num_bins": 1}, "--num-bins must be at least 2"),
        ({"policy": "beta", "tau": 2.0}, "--tau and --learn-tau apply to the gibbs and unimodal heads, not to beta"),
        ({"learn_tau": True, "tau": 3.5}, "strictly between"),
        ({"env_id": "NoSuchEnv-v0"}, "cannot make environment"),
        ({"env_id": "CartPole-v1"}, "the heads need a bounded Box"),
        ({"output_dir": "/proc/no-such-folder"}, "cannot create the run folder"),
        ({"resume": "/no/such/checkpoint.pt"}, "cannot read checkpoint"),
        ({"seed": -1}, "--seed must lie in [0, 2**32) (got -1)"),
        ({"gamma": 1.5}, "--gamma must lie in [0, 1] (got 1.5)"),
        ({"gamma": -0.1}, "--gamma must lie in [0, 1] (got -0.1)"),
        ({"gae_lambda": 2.0}, "--gae-lambda must lie in [0, 1] (got 2.0)"),
        ({"vf_coef": -1.0}, "--vf-coef must not be negative (got -1.0)"),
        ({"target_kl": 0.0}, "--target-kl must be positive"),
        ({"tau": float("inf")}, "--tau must be a finite number (got inf)"),
        ({"gamma": float("nan")}, "--gamma must be a finite number (got nan)"),
        ({"ent_coef": float("nan")}, "--ent-coef must be a finite number (got nan)"),
        ({"min_std": 0.3}, "--min-std applies to the gaussian heads and lies in [0, 1) (got 0.3)"),
        ({"policy": "gaussian", "min_std": 1.0}, "--min-std applies to the gaussian heads"),
        # the paper's own ids (mujoco-py), an id whose module is missing
        ({"env_id": "Hopper-v3"}, "Hopper-v3 needs mujoco-py (unmaintained); Hopper-v4 is the same model on the"),
        ({"env_id": "Walker2d-v2"}, "use Walker2d-v4"),
        ({"env_id": "nosuchmodule:Hopper-v4"}, "cannot make environment 'nosuchmodule:Hopper-v4': No module named"),
        # a run folder inside --output-dir, never outside it
        ({"run_name": "../x"}, "--run-name must name a folder in --output-dir, without '/' or '..' (got '../x')"),
        ({"run_name": "/tmp/x"}, "--run-name must name a folder in --output-dir"),
        ({"run_name": ".."}, "--run-name must name a folder in --output-dir"),
        ({"resume": ""}, "cannot read checkpoint ''"),
        # sizes far above any use fail here, not out of memory (or in math.expm1) later
        ({"num_bins": 1420}, "--num-bins must be at least 2 and at most 1000 for this head (got 1420)"),
        ({"num_bins": 101, "unimodal_variant": "released"}, "at most 100 for this head (got 101)"),
        ({"num_bins": 101, "unimodal_variant": "paper"}, "at most 100 for this head (got 101)"),
        ({"hidden_size": 1_000_000}, "--hidden-size must be positive and at most 4096 (got 1000000)"),
        ({"value_hidden_size": 5000}, "--value-hidden-size must be positive and at most 4096"),
        ({"num_envs": 100_000}, "--num-envs must be positive and at most 256 (got 100000)"),
        ({"num_steps": 1, "total_timesteps": 1, "num_minibatches": 1}, "a rollout (1 steps) must have at least 2"),
        # positive in float64, but 0 or infinite in the float32 the head computes in
        ({"tau": 1e-300}, "--tau must lie in [0.001, 1000] (got 1e-300)"),
        ({"tau": 1e300}, "--tau must lie in [0.001, 1000] (got 1e+300)"),
        ({"learn_tau": True, "tau_max": 1e300}, "within [0.001, 1000]"),
        ({"learn_tau": True, "tau": 2.0, "tau_min": 1e-300}, "within [0.001, 1000]"),
    ],
)
def test_bad_input_is_a_usage_error(tmp_path, settings, fragment):
    args = ppo.Args(**(TINY | dict(output_dir=str(tmp_path)) | settings))
    with pytest.raises(ppo.UsageError, match=re.escape(fragment)):
        ppo.train(args)
    if "resume" not in settings and "output_dir" not in settings:
        assert not any(tmp_path.iterdir())  # refused before anything started: no run folder


def test_the_command_line_prints_one_line_and_exits_2(tmp_path):
    result = run_script("ppo_unimodal.py", "--learning-rate", "nan", "--output-dir", str(tmp_path), check=False)
    assert_one_line_error(result, "--learning-rate must be a finite number (got nan)")


def test_a_resumed_run_keeps_its_settings_and_takes_only_budget_logging_and_saving(tmp_path):
    """--resume with a flag or two: every other setting is the checkpoint's, not the default."""
    train_in_process(ppo, tmp_path, save_model=True, **TINY)  # num_minibatches 4, update_epochs 2, 128 steps
    checkpoint = str(tmp_path / "run" / "checkpoint.pt")
    result = run_script("ppo_unimodal.py", "--resume", checkpoint, "--num-minibatches", "8", check=False)
    assert_one_line_error(result, "keeps its own settings; it was saved with --num-minibatches 4 (given 8)")
    result = run_script("ppo_unimodal.py", "--resume", checkpoint, "--no-anneal-lr", check=False)
    assert_one_line_error(result, "--anneal-lr True (given False)")
    run_script("ppo_unimodal.py", "--resume", checkpoint, "--total-timesteps", "256", "--eval-every", "1")
    resumed = json.loads((tmp_path / "run" / "summary.json").read_text())["args"]
    assert resumed["num_minibatches"] == 4 and resumed["update_epochs"] == 2 and resumed["num_steps"] == 64
    assert resumed["total_timesteps"] == 256 and resumed["eval_every"] == 1 and resumed["save_model"]
    result = run_script("ppo_unimodal.py", "--resume", checkpoint, check=False)  # its own budget: already done
    assert_one_line_error(result, "is finished at step 256: to train on, give a --total-timesteps beyond it")


def test_resume_and_eval_checkpoint_together_is_one_line(tmp_path):
    result = run_script("ppo_unimodal.py", "--resume", "a.pt", "--eval-checkpoint", "b.pt", check=False)
    assert_one_line_error(result, "--resume and --eval-checkpoint exclude each other")


def test_a_second_ctrl_c_says_where_the_last_checkpoint_is(tmp_path):
    run = ppo.Run(None, None, None, None, None, str(tmp_path), None, False, 0)
    run.handle_signal(signal.SIGINT, None)
    with pytest.raises(KeyboardInterrupt, match="this run wrote no checkpoint"):
        run.handle_signal(signal.SIGINT, None)
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(KeyboardInterrupt, match=re.escape(f"continue with --resume {tmp_path / 'checkpoint.pt'}")):
        run.handle_signal(signal.SIGINT, None)


def test_checkpoints_that_cannot_continue_are_refused(tmp_path):
    train_in_process(ppo, tmp_path, save_model=True, **TINY | dict(policy="gaussian"))
    checkpoint = str(tmp_path / "run" / "checkpoint.pt")
    refusals = [
        ({"policy": "unimodal"}, "other settings: --policy gaussian (given unimodal)"),
        ({"policy": "gaussian", "num_steps": 32}, "--num-steps 64 (given 32)"),
        ({"policy": "gaussian", "total_timesteps": 128}, "is finished at step 128"),
        ({"policy": "gaussian", "total_timesteps": 64}, "at step 128: to train on, give a --total-timesteps beyond it"),
    ]
    for settings, fragment in refusals:
        with pytest.raises(ppo.UsageError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
            ppo.train(ppo.Args(**(TINY | dict(resume=checkpoint, total_timesteps=256) | settings)))
    torch.save({"algorithm": "trpo", "args": {}}, tmp_path / "trpo.pt")
    with pytest.raises(ppo.UsageError, match=re.escape("is not a (complete) checkpoint of ppo_unimodal.py")):
        ppo.load_checkpoint(str(tmp_path / "trpo.pt"))
    # a loadable checkpoint of this script with a part missing: one line (no KeyError), to resume or to evaluate
    saved = torch.load(checkpoint, weights_only=False)
    del saved["normalizer"]
    torch.save(saved, tmp_path / "incomplete.pt")
    result = run_script("ppo_unimodal.py", "--eval-checkpoint", str(tmp_path / "incomplete.pt"), check=False)
    assert_one_line_error(result, "is not a (complete) checkpoint of ppo_unimodal.py")
    with pytest.raises(ppo.UsageError, match=re.escape("is not a (complete) checkpoint")):
        ppo.train(ppo.Args(**(TINY | dict(resume=str(tmp_path / "incomplete.pt"), total_timesteps=256))))


def test_a_failed_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    train_in_process(ppo, tmp_path, save_model=True, **TINY)
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    before = checkpoint.read_bytes()

    def full_disk(state, path):
        open(path, "wb").write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ppo.torch, "save", full_disk)
    with pytest.raises(ppo.RunError, match="cannot write checkpoint .*No space left on device"):
        train_in_process(ppo, tmp_path, resume=str(checkpoint), **TINY | dict(total_timesteps=256))
    assert checkpoint.read_bytes() == before and not (tmp_path / "run" / "checkpoint.pt.tmp").exists()


def test_a_summary_cut_short_is_never_left_for_the_resume(tmp_path, monkeypatch):
    """summary.json appears whole or not at all: a write that fails half-way (a full disk) leaves the
    final checkpoint and no summary, and the resume finishes the run (a torn summary would stop it,
    and the sweep that records it, on unreadable JSON)."""

    def full_disk(summary, file, **kwargs):
        file.write("{")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ppo.json, "dump", full_disk)
    with pytest.raises(OSError, match="No space left on device"):
        train_in_process(ppo, tmp_path, save_model=True, **TINY)
    monkeypatch.undo()
    assert not (tmp_path / "run" / "summary.json").exists()
    summary = train_in_process(ppo, tmp_path, resume=str(tmp_path / "run" / "checkpoint.pt"), **TINY)
    assert summary["global_step"] == 128 and json.loads((tmp_path / "run" / "summary.json").read_text()) == summary


def test_non_finite_loss_stops_with_status_1_and_keeps_the_checkpoint(tmp_path):
    train_in_process(ppo, tmp_path, save_model=True, **TINY)
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    saved = torch.load(checkpoint, weights_only=False)
    saved["args"]["learning_rate"] = 1e30  # a resumed run keeps its settings: this one diverges
    torch.save(saved, checkpoint)
    shutil.copy(checkpoint, tmp_path / "before.pt")
    result = run_script("ppo_unimodal.py", "--env-id", "Hopper-v4", "--num-steps", "64", "--num-minibatches", "4",
                        "--total-timesteps", "384", "--learning-rate", "1e30", "--save-every", "1",
                        "--resume", str(checkpoint), check=False)  # fmt: skip
    assert_one_line_error(result, "non-finite", status=1)
    assert "at iteration 3" in result.stderr or "at iteration 4" in result.stderr
    assert checkpoint.read_bytes() == (tmp_path / "before.pt").read_bytes()


def test_eta_shows_days():
    assert ppo.duration(300_000_000 / 2000) == "1d 17:40:00"
    assert ppo.duration(59) == "0d 00:00:59"


@pytest.mark.learning
@pytest.mark.parametrize("policy", ["unimodal", "gaussian", "discrete-gaussian"])
def test_learns_inverted_pendulum(tmp_path, policy):
    summary = train_in_process(ppo, tmp_path, env_id="InvertedPendulum-v4", policy=policy, total_timesteps=50_000,
                               seed=1, eval_every=0)  # fmt: skip
    assert summary["final_eval_mean"] >= 500, summary["final_eval_returns"]
